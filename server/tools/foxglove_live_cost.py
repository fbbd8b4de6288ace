"""What Foxglove live costs usmd: its CPU with 100 paper-case simulations (50 states/s each)
without --foxglove, with it and no Foxglove client, and with one client subscribed to every
robot's states, then to all four channels of every robot (BENCHMARKS.md, "Foxglove live").

    cargo build --release -p usm-server --bin usmd
    target/test-venv/bin/python server/tools/foxglove_live_cost.py    (websocket-client, a
    dependency of selenium in tests/python/requirements.txt)
"""
import json, os, pathlib, subprocess, sys, tempfile, threading, time, urllib.request
import websocket
ROOT = pathlib.Path(__file__).resolve().parents[2]
USMD = os.environ.get("USMD_BIN", str(ROOT / "target" / "release" / "usmd"))
REC = tempfile.mkdtemp()
http = "127.0.0.1:18181"; fox = "127.0.0.1:18765"
def start(foxglove):
    extra = ["--foxglove", fox] if foxglove else []
    return subprocess.Popen([USMD, "serve", "--http", http, "--zenoh-listen", "tcp/127.0.0.1:17471", *extra,
                      "--record-dir", REC], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)

def serve(foxglove):
    p = start(foxglove)
    while not p.stdout.readline().startswith("usmd serving"): pass
    sc = json.load(open(ROOT / "scenarios" / "paper-case-1.json")); sc["at_duration"] = "continue"
    for _ in range(100):
        req = urllib.request.Request(f"http://{http}/v1/sims", data=json.dumps(sc).encode(), headers={"content-type": "application/json"})
        urllib.request.urlopen(req, timeout=10).read()
    time.sleep(5)
    return p
p = serve(False)
def cpu():
    f = open(f"/proc/{p.pid}/stat").read().split(")")[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
def measure(label, secs=20):
    c0, t0 = cpu(), time.time(); time.sleep(secs); c1, t1 = cpu(), time.time()
    print(f"{label}: usmd {(c1-c0)/(t1-t0):.3f} cores", flush=True)
measure("100 sims, without --foxglove")
p.terminate(); p.wait(10)
p = serve(True)
measure("100 sims, --foxglove, no Foxglove client")
def client(suffixes, counter):
    ws = websocket.create_connection(f"ws://{fox}/", subprotocols=["foxglove.sdk.v1"], timeout=10)
    chans = {}
    t_end = time.time() + 4
    ws.settimeout(0.5)
    while time.time() < t_end:
        try:
            m = ws.recv()
        except websocket.WebSocketTimeoutException:
            continue
        if isinstance(m, str):
            j = json.loads(m)
            if j.get("op") == "advertise":
                for c in j["channels"]: chans[c["topic"]] = c["id"]
    subs = [{"id": i, "channelId": cid} for i, (t, cid) in enumerate(chans.items()) if any(t.endswith(s) for s in suffixes)]
    ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
    counter["subs"] = len(subs)
    ws.settimeout(10)
    while not counter.get("stop"):
        m = ws.recv()
        if isinstance(m, bytes): counter["n"] = counter.get("n", 0) + 1
    ws.close()
for label, suffixes in [("states only", ["/state"]), ("everything (state, events, scene, tf)", ["/state", "/events", "/foxglove/scene", "/foxglove/tf"])]:
    c = {}
    th = threading.Thread(target=client, args=(suffixes, c), daemon=True); th.start()
    time.sleep(6); n0 = c.get("n", 0); t0 = time.time()
    measure(f"one Foxglove client subscribed to {label} ({c.get('subs')} channels)")
    print(f"   client received {(c.get('n',0)-n0)/(time.time()-t0):.0f} messages/s", flush=True)
    c["stop"] = True; time.sleep(1)
p.terminate(); p.wait(10)
