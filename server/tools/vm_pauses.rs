//! How often, and for how long, this machine stops running us: one thread per CPU spins on
//! the monotonic clock and notes every gap over 2 ms. A gap that every thread sees at the
//! same moment is a pause of the whole machine (on a VM: the hypervisor not running any of
//! its vCPUs), which no scheduling inside it can hide; a gap of one thread alone is that CPU
//! taken by something else (another thread, an interrupt, a single vCPU descheduled). Run it
//! with nothing else busy; it keeps every CPU fully busy itself.
//!
//! cargo run --release -p usm-server --example vm_pauses -- 300

use std::time::{Duration, Instant};

/// Gaps shorter than this are not noted.
const NOTE_OVER: Duration = Duration::from_millis(2);

/// Gaps longer than this are listed one by one (they are what makes steps late).
const LIST_OVER: Duration = Duration::from_millis(10);

fn main() -> anyhow::Result<()> {
    let seconds: f64 = std::env::args().nth(1).map_or(Ok(60.0), |s| s.parse())?;
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let t0 = Instant::now();
    let end = t0 + Duration::from_secs_f64(seconds);
    let spinners: Vec<_> = (0..threads)
        .map(|_| {
            std::thread::spawn(move || {
                // (start since t0, length) of every gap.
                let mut gaps: Vec<(Duration, Duration)> = Vec::new();
                let mut last = Instant::now();
                while last < end {
                    let now = Instant::now();
                    if now - last > NOTE_OVER {
                        gaps.push((last - t0, now - last));
                    }
                    last = now;
                }
                gaps
            })
        })
        .collect();
    let gaps: Vec<Vec<(Duration, Duration)>> = spinners
        .into_iter()
        .map(|t| t.join().map_err(|_| anyhow::anyhow!("a spinner panicked")))
        .collect::<Result<_, _>>()?;
    let ms = |d: Duration| d.as_secs_f64() * 1e3;
    println!("{threads} spinning threads, {seconds:.0} s");
    for (i, g) in gaps.iter().enumerate() {
        let total: Duration = g.iter().map(|&(_, d)| d).sum();
        let long = g.iter().filter(|&&(_, d)| d > LIST_OVER).count();
        println!("thread {i}: {} gaps over 2 ms, {:.1} ms in all; {long} over 10 ms", g.len(), ms(total));
    }
    let overlaps = |a: (Duration, Duration), b: (Duration, Duration)| a.0 < b.0 + b.1 && b.0 < a.0 + a.1;
    let mut whole = Duration::ZERO;
    let mut single = Duration::ZERO;
    for (i, g) in gaps.iter().enumerate() {
        for &gap in g.iter().filter(|&&(_, d)| d > LIST_OVER) {
            let everyone = gaps.iter().enumerate().all(|(j, o)| j == i || o.iter().any(|&x| overlaps(gap, x)));
            if everyone {
                whole += gap.1;
            } else {
                single += gap.1;
            }
            println!(
                "thread {i}: {:.1} ms at {:.2} s, {}",
                ms(gap.1),
                gap.0.as_secs_f64(),
                if everyone { "every other thread stopped too" } else { "alone" }
            );
        }
    }
    // Gaps seen by every thread are counted once per thread above.
    println!(
        "gaps over 10 ms: {:.1} ms with every thread stopped (per thread), {:.1} ms alone",
        ms(whole) / threads as f64,
        ms(single)
    );
    Ok(())
}
