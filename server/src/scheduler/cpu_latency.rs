//! A Linux PM QoS CPU latency request (`/dev/cpu_dma_latency`), held while `usmd serve` runs
//! with `--cpu-latency-us N`: idle CPUs then only enter idle states that wake within N
//! microseconds; with 0 they poll instead of halting. It is the setting that real-time
//! tools make for their run (rt-tests' `cyclictest` writes 0 by default; tuned's
//! `latency-performance` profile holds it too), at the price of idle power.
//!
//! Why usmd offers it: on a machine whose kernel halts an idle vCPU at once, every wake-up
//! pays the exit from the idle state and finds cold caches, both in Zenoh's delivery and in
//! the next step; with the request held, the latency and the CPU for the same work fall
//! (docs/performance-notes.md, "With `--cpu-latency-us 0` and fine pacing", has the
//! figures). The request is system-wide, so it also serves subscribers on the same host,
//! and it ends when the file is closed (when usmd exits, however it exits).

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

/// The kernel's device for CPU latency requests.
pub const DEVICE: &str = "/dev/cpu_dma_latency";

#[derive(Debug, thiserror::Error)]
pub enum CpuLatencyError {
    #[error("cpu_latency_us: {value} us is out of range 0..={max}")]
    OutOfRange { value: u64, max: i32 },
    #[error("cpu_latency_us: opening {path} (writable by root only by default)")]
    Open { path: PathBuf, source: std::io::Error },
    #[error("cpu_latency_us: writing the request to {path}")]
    Write { path: PathBuf, source: std::io::Error },
}

/// An open request; the kernel drops it when this is dropped.
#[derive(Debug)]
pub struct CpuLatencyRequest {
    _file: File,
    pub latency_us: u32,
}

/// Opens `path` (normally [`DEVICE`]) and writes the request as the kernel reads it: one
/// native-endian `s32` in microseconds (a write of exactly four bytes).
pub fn hold_at(path: &Path, latency_us: u64) -> Result<CpuLatencyRequest, CpuLatencyError> {
    let value =
        i32::try_from(latency_us).map_err(|_| CpuLatencyError::OutOfRange { value: latency_us, max: i32::MAX })?;
    let mut file = std::fs::OpenOptions::new()
        .write(true)
        .open(path)
        .map_err(|source| CpuLatencyError::Open { path: path.to_owned(), source })?;
    file.write_all(&value.to_ne_bytes()).map_err(|source| CpuLatencyError::Write { path: path.to_owned(), source })?;
    Ok(CpuLatencyRequest { _file: file, latency_us: value.unsigned_abs() })
}

/// [`hold_at`] on the kernel's device.
pub fn hold(latency_us: u64) -> Result<CpuLatencyRequest, CpuLatencyError> {
    hold_at(Path::new(DEVICE), latency_us)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_one_native_endian_s32() {
        let dir = std::env::temp_dir().join(format!("usm-cpu-latency-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("dev");
        std::fs::write(&path, b"").unwrap();
        let req = hold_at(&path, 75).unwrap();
        assert_eq!(req.latency_us, 75);
        assert_eq!(std::fs::read(&path).unwrap(), 75i32.to_ne_bytes());
        drop(req);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn errors_name_the_setting_and_the_reason() {
        let e = hold_at(Path::new("/nonexistent/usm/cpu_dma_latency"), 0).unwrap_err().to_string();
        assert!(e.starts_with("cpu_latency_us: opening /nonexistent/usm/cpu_dma_latency"), "{e}");
        let e = hold_at(Path::new("/dev/null"), u64::from(u32::MAX)).unwrap_err().to_string();
        assert!(e.contains("out of range"), "{e}");
    }
}
