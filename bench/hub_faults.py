"""The hub's history under forgery and bad disks, windows counted by id (issue #20).

Real processes on loopback: `zenvio hub` (python -m zenvio.hub.service.cli) and synthetic
agents (python -m zenvio.agent.node_cli --synthetic). The truth is what the agent itself
holds (its history queryable); each scenario counts the agent's window ids (genuine), those
the hub holds with the agent's own content after recovery, and the lost ones:

- forged: 200 forged windows for agent 0 with ids 0..199 reach the hub before the agent
  starts; the genuine windows that arrive later are kept aside as conflicts, the recovery
  asks the agent and its answers replace the forged ones;
- sigkill: the hub SIGKILLed and restarted while the agent runs;
- corrupt (pages, header, truncated): the hub killed, its database damaged, the hub
  restarted: the file is moved aside, a fresh one refilled from the live agent;
- full: the hub's disk fills while the agent publishes (a small tmpfs when this process may
  mount one, else RLIMIT_FSIZE on the hub process, SIGXFSZ ignored: EFBIG), then space
  comes back (the filler removed / the limit lifted with prlimit): the hub's probe resumes
  ingest and the recovery refetches what could not be stored;
- restart: the agent restarted with a new session epoch (only once the wire carries
  ``epoch``): both runs' windows kept.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.hub_faults [--only forged,corrupt,full]

Writes bench/results/hub_faults.md. tests/integration/test_hub_faults.py runs the same
scenarios and asserts on their figures.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import signal
import sqlite3
import subprocess
import sys
import tempfile
import time
from dataclasses import fields
from pathlib import Path

import numpy as np
import zenoh

from tests.integration.procs import read_events, stop_process_groups, wait_for
from zenvio.hub.service.history_queries import query_hub
from zenvio.protocol import codec, keys, messages
from zenvio.protocol.traffic import encoding_for
from zenvio.protocol.zenoh_config import ZenohOptions, build_config, free_tcp_port, loopback_endpoint

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable
ENV = dict(os.environ, OMP_NUM_THREADS="1")
RESULTS = REPO / "bench" / "results" / "hub_faults.md"


# ---------------------------------------------------------------------- processes
def spawn_agent(tmp: Path, aid: str, fleet: str, port: int, connect: list[int], seconds: float,
                speed: float = 2.0, tag: str = "") -> subprocess.Popen:
    name = f"agent{aid}{tag}"
    cmd = [PY, "-m", "zenvio.agent.node_cli", "--synthetic", str(seconds), "--id", aid, "--fleet", fleet,
           "--listen", loopback_endpoint(port), "--window-s", "0.5", "--keyframe-hz", "2", "--speed", str(speed),
           "--stay", "--events", str(tmp / f"{name}.jsonl")]
    for c in connect:
        cmd += ["--connect", loopback_endpoint(c)]
    return subprocess.Popen(cmd, cwd=REPO, env=ENV, stdout=subprocess.DEVNULL,
                            stderr=open(tmp / f"{name}.stderr", "ab"), start_new_session=True)


def spawn_hub(tmp: Path, data: Path, fleet: str, port: int, connect: list[int], fsize: int | None = None,
              *extra: str) -> subprocess.Popen:
    cmd = [PY, "-m", "zenvio.hub.service.cli", "--fleet", fleet, "--data-dir", str(data), "--listen",
           loopback_endpoint(port), "--events", str(tmp / "hub.jsonl"), "--recovery-interval", "1",
           "--consolidation-period", "2", *extra]
    for c in connect:
        cmd += ["--connect", loopback_endpoint(c)]

    def limits():  # a full disk played by a file-size limit: writes fail with EFBIG, no signal
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        if fsize is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, resource.RLIM_INFINITY))

    return subprocess.Popen(cmd, cwd=REPO, env=ENV, stdout=subprocess.DEVNULL, stderr=open(tmp / "hub.stderr", "ab"),
                            start_new_session=True, preexec_fn=limits)


def kill(p: subprocess.Popen) -> None:
    os.killpg(p.pid, signal.SIGKILL)
    p.wait()


def session_to(*ports: int):
    return zenoh.open(build_config(ZenohOptions(listen=[loopback_endpoint(free_tcp_port())],
                                                connect=[loopback_endpoint(p) for p in ports])))


def agent_windows(session, fleet: str, aid: str) -> dict[int, messages.HistoryWindow]:
    """The agent's own windows (its history queryable): the truth to count against."""
    req = messages.HistoryRequest("bench", 1, -1e6, 1e9, aid)
    replies = session.get(keys.agent_history_key(fleet, aid), payload=codec.encode(req),
                          encoding=encoding_for("HistoryRequest"), consolidation=zenoh.ConsolidationMode.NONE,
                          timeout=5.0)
    out = {}
    for r in replies:
        if r.ok is not None:
            w = codec.decode("HistoryWindow", r.ok.payload.to_bytes())
            out[w.window_id] = w
    return out


def hub_windows(session, fleet: str, aid: str) -> dict[tuple[int, int], messages.HistoryWindow]:
    """{(epoch, window id): window} the hub serves for agent ``aid`` ({} when it does not answer)."""
    try:
        rows = query_hub(session, fleet, kind="window", agent=aid, timeout_s=3.0)
    except ValueError:
        return {}
    return {(int(a.get("epoch", 0)), int(a["record_id"])): w for a, w in rows}


def hub_status(session, fleet: str) -> dict:
    try:
        rows = query_hub(session, fleet, kind="status", timeout_s=2.0)
    except ValueError:
        return {}
    return rows[0][0] if rows else {}


def same_window(a: messages.HistoryWindow, b: messages.HistoryWindow) -> bool:
    return (a.window_id == b.window_id and getattr(a, "epoch", 0) == getattr(b, "epoch", 0)
            and abs(a.t_start - b.t_start) < 1e-9 and abs(a.t_end - b.t_end) < 1e-9
            and np.array_equal(np.asarray(a.clone_t), np.asarray(b.clone_t))
            and np.allclose(np.asarray(a.clone_p_IinG), np.asarray(b.clone_p_IinG)))


def genuine_held(session, fleet: str, aid: str, truth: dict) -> int:
    """How many of the agent's windows the hub holds with the agent's own content (any epoch)."""
    held = hub_windows(session, fleet, aid)
    by_id: dict[int, list] = {}
    for (_, i), w in held.items():
        by_id.setdefault(i, []).append(w)
    return sum(any(same_window(w, t) for w in by_id.get(i, [])) for i, t in truth.items())


def source_done(tmp: Path, name: str) -> bool:
    return any(e["event"] == "source_done" for e in read_events(tmp / f"{name}.jsonl"))


def has_epoch() -> bool:
    return "epoch" in {f.name for f in fields(messages.HistoryWindow)}


# ---------------------------------------------------------------------- scenarios
def forged(tmp: Path, n_forged: int = 200, seconds: float = 10.0) -> dict:
    """Forged windows with the genuine agent's next ids (its epoch, plausible times) stored
    before the genuine ones arrive (issue #20, Why 2)."""
    from tests.unit.test_hub_service_consolidate import make_agent, room_landmarks

    fleet, ph, pa = f"hff{os.getpid()}", free_tcp_port(), free_tcp_port()
    rng = np.random.default_rng(5)
    L, D = room_landmarks(rng)
    tmpl, _ = make_agent("0", L, D, rng, duration=10.0, window_s=0.5)
    hub = spawn_hub(tmp, tmp / "hubdata", fleet, ph, [])
    procs = [hub]
    s = session_to(ph)
    try:
        wait_for(lambda: hub_status(s, fleet), 30, "the hub to answer")
        agent = spawn_agent(tmp, "0", fleet, pa, [ph], seconds, speed=1.0)
        procs.append(agent)
        held0 = wait_for(lambda: hub_windows(s, fleet, "0") if len(hub_windows(s, fleet, "0")) >= 2 else None, 30,
                         "the first genuine windows")
        # the forgery carries the agent's own epoch: wait for its AgentInfo (a forged epoch 0
        # would be refused as stale, and nothing would pre-empt the genuine windows)
        info = wait_for(lambda: [m for _, m in query_hub(s, fleet, kind="info", agent="0")], 20, "the agent's info")
        epoch = int(getattr(info[0], "epoch", 0) or 0)
        nxt = max(i for _, i in held0) + 2  # ahead of what the agent has published
        fake = [messages.HistoryWindow(**{**tmpl[k % len(tmpl)].__dict__, "window_id": nxt + k,
                                          "t_start": 0.5 * (nxt + k) + 0.013, "t_end": 0.5 * (nxt + k) + 0.513,
                                          **({"epoch": epoch} if has_epoch() else {})}) for k in range(n_forged)]
        pub = s.declare_publisher(keys.agent_key(fleet, "0", "window"), encoding=encoding_for("HistoryWindow"))
        for w in fake:
            pub.put(codec.encode(w))
        forged_stored = wait_for(lambda: hub_status(s, fleet).get("stored", {}).get("window", {}).get("0", 0)
                                 >= n_forged, 20, "the forged windows stored") and n_forged
        # the agent may have published an id >= nxt before its forgery was stored: that one was
        # not pre-empted (the forgery arrived second and is kept aside as 'differs', not 'displaced')
        held_at_forge = hub_windows(s, fleet, "0")
        wait_for(lambda: source_done(tmp, "agent0"), 40, "the agent's source done")
        truth = agent_windows(s, fleet, "0")
        t0 = time.monotonic()
        wait_for(lambda: genuine_held(s, fleet, "0", truth) == len(truth), 20, "the genuine history restored")
        settle_s = time.monotonic() - t0
        st = hub_status(s, fleet)
        held = hub_windows(s, fleet, "0")
    finally:
        s.close()
        stop_process_groups(procs)
    c = st.get("conflicts", {}).get("0", {})
    intact = genuine_held_offline(held, truth)
    return {"scenario": "forged (future ids first)", "genuine": len(truth), "forged": forged_stored,
            "pre_empted": len([i for i, t in truth.items()
                               if i >= nxt and not genuine_held_offline(held_at_forge, {i: t})]), "intact": intact, "lost": len(truth) - intact,
            "recovered": st.get("recovered", {}).get("0", 0),
            "conflicts_kept": c.get("kept", 0), "conflicts_unresolved": c.get("unresolved", 0),
            "displaced": c.get("displaced", 0), "forged_still_stored": sum(1 for (_, i) in held if i not in truth),
            "settle_s": round(settle_s, 1)}


def genuine_held_offline(held: dict, truth: dict) -> int:
    return sum(any(same_window(w, t) for (_, j), w in held.items() if j == i) for i, t in truth.items())


def _damage_pages(db: Path, rng) -> None:
    n = db.stat().st_size // 4096
    with open(db, "r+b") as f:
        for page in rng.choice(np.arange(1, n), max(2, n // 4), replace=False):
            f.seek(int(page) * 4096)
            f.write(rng.bytes(4096))


def _damage_header(db: Path, rng) -> None:
    with open(db, "r+b") as f:
        f.write(rng.bytes(100))


def _damage_truncate(db: Path, rng) -> None:
    os.truncate(db, db.stat().st_size // 2 + 512)


DAMAGE = {"pages": _damage_pages, "header": _damage_header, "truncated": _damage_truncate}


def sigkill_and_corrupt(tmp: Path, damages=("pages", "header", "truncated"), seconds: float = 8.0) -> list[dict]:
    """One live agent; the hub SIGKILLed and restarted, then killed, its database damaged
    (each of ``damages`` in turn) and restarted: windows by id after each restart."""
    fleet, pa = f"hfc{os.getpid()}", free_tcp_port()
    data = tmp / "hubdata"
    db = data / "history.sqlite"
    agent = spawn_agent(tmp, "0", fleet, pa, [], seconds)
    procs = [agent]
    s = session_to(pa)
    out = []
    rng = np.random.default_rng(11)
    try:
        hub = spawn_hub(tmp, data, fleet, free_tcp_port(), [pa])
        procs.append(hub)
        wait_for(lambda: source_done(tmp, "agent0"), 40, "the agent's source done")
        truth = agent_windows(s, fleet, "0")
        wait_for(lambda: genuine_held(s, fleet, "0", truth) == len(truth), 20, "the hub holding every window")
        for fault in ("sigkill", *damages):
            kill(hub)
            before = genuine_held_db(db, truth) if fault == "sigkill" else None
            moved_before = set(data.glob("history.sqlite.corrupt-*"))
            if fault != "sigkill":
                con = sqlite3.connect(db)  # the WAL folded in (and removed): damage the file itself
                con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
                con.close()
                held_before = genuine_held_db(db, truth)
                DAMAGE[fault](db, rng)
                before = held_before
            t0 = time.monotonic()
            hub = spawn_hub(tmp, data, fleet, free_tcp_port(), [pa])
            procs.append(hub)
            wait_for(lambda: genuine_held(s, fleet, "0", truth) == len(truth), 30, f"every window back after {fault}")
            took = time.monotonic() - t0
            st = hub_status(s, fleet)
            moved = sorted(set(data.glob("history.sqlite.corrupt-*")) - moved_before)
            out.append({"scenario": fault if fault == "sigkill" else f"corrupt: {fault}", "genuine": len(truth),
                        "held_before_restart": before, "intact": len(truth), "lost": 0,
                        "recovered": st.get("recovered", {}).get("0", 0),
                        "moved_aside": [p.name for p in moved if not p.name.endswith(("-wal", "-shm"))],
                        "hub_alive": hub.poll() is None, "store": st.get("store"),
                        "check": (st.get("store_check") or {}).get("mode"), "settle_s": round(took, 1)})
    finally:
        s.close()
        stop_process_groups(procs)
    out.append({"hub_exit_codes": [p.returncode for p in procs[1:]],
                "tracebacks": (tmp / "hub.stderr").read_text(errors="replace").count("Traceback")})
    return out


def genuine_held_db(db: Path, truth: dict) -> int:
    """Windows of agent 0 the database file holds with the agent's content (read directly)."""
    try:
        con = sqlite3.connect(f"{db.resolve().as_uri()}?mode=ro", uri=True)
        try:
            rows = con.execute("SELECT payload FROM records WHERE kind='window' AND agent_id=0").fetchall()
        finally:
            con.close()
    except sqlite3.DatabaseError:
        return 0
    ws = [codec.decode("HistoryWindow", bytes(r[0])) for r in rows]
    return sum(1 for w in ws if w.window_id in truth and same_window(w, truth[w.window_id]))


def _try_tmpfs(mnt: Path, size: str) -> bool:
    mnt.mkdir(parents=True, exist_ok=True)
    try:
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mnt)], capture_output=True,
                           timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return r.returncode == 0


def _fill(mnt: Path) -> Path:
    filler = mnt / "filler"
    with open(filler, "wb") as f:
        try:
            while True:
                f.write(b"\0" * 65536)
                f.flush()
        except OSError:
            pass
    return filler


def full_disk(tmp: Path, seconds: float = 14.0, prefer: str = "tmpfs") -> dict:
    """The hub's disk fills mid-run and space comes back: windows by id, .tmp litter,
    warnings, how the fault was made (tmpfs | rlimit)."""
    fleet, pa, ph = f"hfd{os.getpid()}", free_tcp_port(), free_tcp_port()
    mnt = tmp / "small-disk"
    how = "tmpfs" if prefer == "tmpfs" and _try_tmpfs(mnt, "8m") else "rlimit"
    data = mnt / "hubdata" if how == "tmpfs" else tmp / "hubdata"
    agent = spawn_agent(tmp, "0", fleet, pa, [], seconds, speed=1.0)
    procs = [agent]
    s = session_to(pa)
    filler = None
    try:
        hub = spawn_hub(tmp, data, fleet, ph, [pa])
        procs.append(hub)
        wait_for(lambda: len(hub_windows(s, fleet, "0")) >= 4, 30, "the first windows stored")
        if how == "tmpfs":
            filler = _fill(mnt)
        else:  # the files the hub writes may not grow past 64 kB from now on (EFBIG)
            resource.prlimit(hub.pid, resource.RLIMIT_FSIZE, (65536, resource.RLIM_INFINITY))
        held_at_full = len(hub_windows(s, fleet, "0"))
        wait_for(lambda: hub_status(s, fleet).get("store") == "full", 20, "the hub to see a full store")
        time.sleep(3.0)  # the agent keeps publishing into a full disk
        st_full = hub_status(s, fleet)
        if how == "tmpfs":
            filler.unlink()
        else:
            resource.prlimit(hub.pid, resource.RLIMIT_FSIZE, (resource.RLIM_INFINITY, resource.RLIM_INFINITY))
        t0 = time.monotonic()
        wait_for(lambda: hub_status(s, fleet).get("store") == "ok", 20, "the store writable again")
        wait_for(lambda: source_done(tmp, "agent0"), 40, "the agent's source done")
        truth = agent_windows(s, fleet, "0")
        wait_for(lambda: genuine_held(s, fleet, "0", truth) == len(truth), 30, "every window back")
        took = time.monotonic() - t0
        st = hub_status(s, fleet)
        tmp_files = [str(p) for p in data.rglob("*.tmp")]
        alive = hub.poll() is None
    finally:
        s.close()
        stop_process_groups(procs)
        if how == "tmpfs":
            subprocess.run(["umount", "-l", str(mnt)], capture_output=True)
    warnings = (tmp / "hub.stderr").read_text(errors="replace").count("no room to write")
    refused = st_full.get("store_refused_full", {}).get("0", 0)
    return {"scenario": f"full disk ({how})", "genuine": len(truth), "held_when_full": held_at_full,
            "refused_while_full": refused, "intact": len(truth), "lost": 0,
            "recovered": st.get("recovered", {}).get("0", 0), "recovery_paused": st_full.get("recovery_paused", 0),
            "full_warnings": warnings, "tmp_files_left": len(set(tmp_files)), "hub_alive": alive,
            "settle_s": round(took, 1)}


def restart_epoch(tmp: Path, seconds: float = 4.0) -> dict:
    """The agent restarted (a new session epoch): both runs' windows kept apart."""
    fleet, pa, ph = f"hfe{os.getpid()}", free_tcp_port(), free_tcp_port()
    hub = spawn_hub(tmp, tmp / "hubdata", fleet, ph, [])
    procs = [hub]
    s = session_to(ph)
    try:
        wait_for(lambda: hub_status(s, fleet), 30, "the hub to answer")
        truths = []
        for run in ("a", "b"):
            agent = spawn_agent(tmp, "0", fleet, pa, [ph], seconds, tag=run)
            procs.append(agent)
            wait_for(lambda: source_done(tmp, f"agent0{run}"), 40, f"run {run} done")
            truth = agent_windows(s, fleet, "0")
            if run == "a":
                wait_for(lambda: genuine_held(s, fleet, "0", truth) == len(truth), 20, f"run {run} stored")
            else:
                time.sleep(2.0)  # its recovery sweeps have run
                wait_for(lambda: genuine_held(s, fleet, "0", truth) == len(truth)
                         or set(hub_status(s, fleet).get("epochs", {}).get("0", {})) <= {"0"}, 20, f"run {run} stored")
            truths.append(truth)
            if run == "b" and set(hub_status(s, fleet).get("epochs", {}).get("0", {})) <= {"0"}:
                break  # the hub files every window under epoch 0: run b cannot be stored beside run a
            if run == "a":
                stop_process_groups([agent])
        held = hub_windows(s, fleet, "0")
        st = hub_status(s, fleet)
    finally:
        s.close()
        stop_process_groups(procs)
    first_kept = genuine_held_offline(held, truths[0])
    second_kept = genuine_held_offline(held, truths[1])
    return {"scenario": "agent restart (new epoch)", "genuine": len(truths[0]) + len(truths[1]),
            "intact": first_kept + second_kept, "lost": len(truths[0]) + len(truths[1]) - first_kept - second_kept,
            "epochs": st.get("epochs", {}).get("0", {}), "conflicts_kept": st.get("conflicts_total", 0),
            "epochs_filed": set(st.get("epochs", {}).get("0", {})) != {"0"}}


# ---------------------------------------------------------------------- the table
def table(rows: list[dict]) -> str:
    head = ("scenario", "genuine", "intact", "lost", "recovered", "conflicts_kept", "notes")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        notes = {k: v for k, v in r.items() if k not in head and k != "scenario"}
        lines.append("| " + " | ".join(str(r.get(k, "")) for k in head[:-1]) + " | "
                     + ", ".join(f"{k}={v}" for k, v in notes.items()) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", default="forged,corrupt,full,restart")
    ap.add_argument("--out", default=str(RESULTS))
    args = ap.parse_args(argv)
    todo = args.only.split(",")
    rows, extra = [], []
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        if "forged" in todo:
            (d / "f").mkdir()
            rows.append(forged(d / "f"))
        if "corrupt" in todo:
            (d / "c").mkdir()
            res = sigkill_and_corrupt(d / "c")
            rows += res[:-1]
            extra.append(res[-1])
        if "full" in todo:
            (d / "d").mkdir()
            rows.append(full_disk(d / "d"))
            (d / "e").mkdir()
            rows.append(full_disk(d / "e", prefer="rlimit"))
        if "restart" in todo and has_epoch():
            (d / "r").mkdir()
            rows.append(restart_epoch(d / "r"))
    text = (f"# The hub's history under forgery and bad disks (windows counted by id)\n\n"
            f"    OMP_NUM_THREADS=1 .venv/bin/python -m bench.hub_faults --only {args.only}\n\n"
            f"Measured {time.strftime('%Y-%m-%d', time.gmtime())}, one synthetic agent (0.5 s windows) and the hub "
            f"as real processes on loopback. genuine: the agent's own window ids (its history queryable); intact: "
            f"held by the hub with the agent's content after the fault and its recovery; recovered: windows the "
            f"hub refetched (or replaced by the agent's own answer) in that run.\n\n{table(rows)}\n\n"
            + "".join(f"Hub processes: {json.dumps(e)}\n" for e in extra)
            + ("" if has_epoch() or "restart" not in todo else
               "\nagent restart (new epoch): not measured, the wire does not carry `epoch` yet.\n")
            + "".join("\nagent restart (new epoch): the hub's ingest still files every record under epoch 0 "
                      "(it does not pass `epoch=` to HistoryStore.put), so the second run's windows are kept aside "
                      "in `conflicts` (on disk, reported), not beside the first run.\n"
                      for r in rows if r.get("epochs_filed") is False)
            + "\nBefore (issue #20, Why 2 and 4): 199 forged windows with future ids pre-empted 15 genuine ones "
              "(lost, not repairable by recovery); a corrupt database made the hub exit with a raw traceback; a "
              "full disk lost 55 of 60 windows and left zero-byte `.tmp` files. recovered counts the windows the "
              "agent's own answer replaced too (forged: `displaced`). full disk: `tmpfs` is a 8 MB tmpfs filled "
              "by a file then freed; `rlimit` is RLIMIT_FSIZE = 64 kB set on the running hub (prlimit, SIGXFSZ "
              "ignored: EFBIG) then lifted; in both the hub's probe (every 3 s) resumes ingest and the recovery "
              "refetches the refused windows. corrupt: the hub SIGKILLed, the WAL folded in, the file damaged "
              "(a quarter of its pages overwritten / its first 100 bytes / cut to half), the hub restarted.\n")
    Path(args.out).write_text(text, encoding="utf-8")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
