"""Wire protocol benchmark: sizes, uplink, latency against raw Zenoh, codec time.

    .venv/bin/python -m bench.protocol_wire [--rounds N (1000)] [--scenario ar_table --duration 10]
                                            [--out bench/results/protocol_wire.md]

Prints, in one run: message size per type for the default configuration (AR-like: 11
clones, 3 SLAM features, 25 tracked features, 400 Hz IMU, 10 Hz camera); the per-agent
uplink at the node's default rates (state 2 Hz, keyframe 2 Hz, 1 s windows; goal
<= 100 kB/s), computed from those sizes and measured in a real ``zenvio fleet`` run; the
one-way latency of a StateSummary against a raw Zenoh put of the same bytes between the
same two processes (goal <= 1.5x), interleaved so both see the same machine load; encode /
decode time per message type.

Latency is stamped, not inferred from round trips: the sender puts CLOCK_MONOTONIC (one
clock for all processes on a host) before encoding and at the put into the attachment, the
receiver stamps arrival, payload copy and decode (and the decode's CPU time). Reported:
put -> decoded and encode + put -> decoded, also for a receiver that reads ``.covariance``
(P is built lazily from its factor), with the breakdown (medians, and means that add up;
the encode holds the Cholesky of P that the PSD-by-construction wire format needs) and the
ratios over consecutive blocks of rounds. Both paths put a payload made just before the
put (raw: a fresh copy of the bytes), after the same gap. The codec table adds the
StateSummary's encode / decode time cold (one call after a 2 ms sleep, as at 2 Hz), and
the encode's Cholesky cold with 1 and with one-per-core BLAS threads.

"Publish" is the put of the encoded message (the goal's path, put -> decoded); the
encode, which holds the Cholesky of P that the PSD-by-construction wire format needs,
is reported beside it (encode + put -> decoded) and per message in the codec table.
"""
from __future__ import annotations

import argparse
import json
import os
import struct
import subprocess
import sys
import tempfile
import time
import timeit
import zlib
from pathlib import Path

import numpy as np
import zenoh
from scipy.linalg.lapack import dpotrf
from threadpoolctl import ThreadpoolController, threadpool_limits

from zenvio.protocol import codec, messages
from zenvio.protocol.zenoh_config import ZenohOptions, build_config, free_tcp_port, loopback_endpoint
from zenvio.sim.scenario import load_scenario
from zenvio.sim.simulate import simulate
from zenvio.sim.simulation_file import write_recording

STATE_HZ, KEYFRAME_HZ, WINDOW_S = 2.0, 2.0, 1.0  # agent/node.py NodeOptions defaults
IMU_HZ, CAM_HZ, K_CLONES, S_SLAM, M_FEATS = 400.0, 10.0, 11, 3, 25


def _quat(rng, n):
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def default_messages(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    dim = 15 + 6 * K_CLONES + 3 * S_SLAM
    A = rng.normal(size=(dim, dim)) * 0.01
    state = messages.StateSummary("0", 1, 12.3, np.r_[_quat(rng, 1)[0], rng.normal(size=12)],
                               np.linspace(11.2, 12.3, K_CLONES), _quat(rng, K_CLONES), rng.normal(size=(K_CLONES, 3)),
                               rng.integers(0, 10**6, S_SLAM), rng.normal(size=(S_SLAM, 3)), A @ A.T + 1e-6 * np.eye(dim))
    B = rng.normal(size=(6, 6)) * 0.01
    kf = messages.Keyframe("0", 123, 12.3, _quat(rng, 1)[0], rng.normal(size=3), B @ B.T, rng.integers(0, 10**6, M_FEATS),
                        rng.normal(size=(M_FEATS, 2)), rng.integers(0, 256, (M_FEATS, 32), dtype=np.uint8))
    K = int(CAM_HZ * WINDOW_S)
    L = int(IMU_HZ * WINDOW_S)
    N = K * M_FEATS
    C = np.kron(np.eye(K), B @ B.T)
    win = messages.HistoryWindow("0", 7, 11.3, 12.3, np.linspace(11.4, 12.3, K), _quat(rng, K), rng.normal(size=(K, 3)), C,
                              rng.integers(0, 10**6, S_SLAM), rng.normal(size=(S_SLAM, 3)), np.repeat(np.arange(K), M_FEATS),
                              rng.integers(0, 10**6, N), rng.normal(size=(N, 2)), np.linspace(11.3, 12.3, L),
                              rng.normal(size=(L, 3)), rng.normal(size=(L, 3)))
    merge = messages.MergeResult("hub", 1, 12.3, "0", [messages.AgentTransform(str(i), _quat(rng, 1)[0], rng.normal(size=3), B @ B.T)
                                                    for i in range(4)], 12, 600, 150, 0.8, {"rmsd_m": 0.05})
    info = messages.AgentInfo("0", "agent", "0.1.0", ["state", "keyframe", "window", "history"], None, "indp-slam", "own")
    freq = messages.FeatureHistoryRequest("1", 3, rng.integers(0, 10**6, 20), 10.0, 12.0)
    fres = messages.FeatureHistoryResponse("0", 3, np.repeat(np.linspace(10, 12, 20), 20), rng.integers(0, 10**6, 400),
                                        rng.normal(size=(400, 2)))
    hreq = messages.HistoryRequest("1", 4, 0.0, 10.0)
    return {m.__class__.__name__: m for m in (info, state, kf, win, merge, freq, fres, hreq)}


# --------------------------------------------------------------------------- echo process


MODES = ("raw", "codec", "codecP")
_STAMPS = struct.Struct("<qq")  # the sender's CLOCK_MONOTONIC ns: round start (before encode), put


def echo_main(port: int) -> int:
    """Peer that receives `bench/ping/{raw,codec,codecP}`, stamps arrival, payload copy and
    decode (codec: decode; codecP: decode and read the covariance; raw: nothing), acks each
    with a 1-byte `bench/pong`, and at `bench/ping/stop` sends back its stamps as JSON."""


    threadpool_limits(1)  # single-threaded BLAS on both sides, like the parent
    clock = time.perf_counter_ns  # CLOCK_MONOTONIC: one clock for every process on the host
    cpu = time.thread_time_ns  # this thread's CPU time: the decode without the waits for a core
    stamps = []
    with zenoh.open(build_config(ZenohOptions(listen=[loopback_endpoint(port)]))) as s:
        sub = s.declare_subscriber("bench/ping/*", zenoh.handlers.FifoChannel(64))
        pong = s.declare_publisher("bench/pong", express=True)
        token = s.liveliness().declare_token("bench/alive/echo")  # noqa: F841
        for sample in sub:
            t_recv = clock()
            mode = str(sample.key_expr).rsplit("/", 1)[1]
            if mode == "stop":
                break
            data = sample.payload.to_bytes()
            t_copy, c_copy = clock(), cpu()
            if mode == "codec":
                codec.decode("StateSummary", data)
            elif mode == "codecP":
                codec.decode("StateSummary", data).covariance
            t_done, c_done = clock(), cpu()
            t_start, t_put = _STAMPS.unpack(sample.attachment.to_bytes())
            stamps.append((mode, t_start, t_put, t_recv, t_copy, t_done, c_done - c_copy))
            pong.put(b"k")
        pong.put(json.dumps(stamps).encode())
    return 0


def latency(rounds: int, payload_msg, gap_s: float = 0.002) -> dict:
    """One-way times (s) per mode from CLOCK_MONOTONIC stamps taken in both processes:
    {mode: {"encode", "transit" (put -> the echo has the sample), "copy" (payload to
    bytes), "decode", "put_to_decoded", "state_to_decoded"} arrays}, plus "bytes". Rounds
    alternate the mode order and are paced ``gap_s`` apart (a summary stream is sparse:
    2 Hz, so each message finds cold caches, as in the node). Rows stay in send order
    (round i of every mode at index i), so blocks of rounds can be compared."""


    clock = time.perf_counter_ns
    port = free_tcp_port()
    child = subprocess.Popen([sys.executable, "-m", "bench.protocol_wire", "--echo", str(port)])
    try:
        with zenoh.open(build_config(ZenohOptions(connect=[loopback_endpoint(port)]))) as s:
            alive = s.liveliness().declare_subscriber("bench/alive/*", zenoh.handlers.FifoChannel(4), history=True)
            alive.recv()
            sub = s.declare_subscriber("bench/pong", zenoh.handlers.FifoChannel(64))
            pubs = {m: s.declare_publisher(f"bench/ping/{m}", express=True) for m in MODES + ("stop",)}
            raw_bytes = codec.encode(payload_msg)
            while not pubs["raw"].matching_status.matching:
                time.sleep(0.01)
            time.sleep(0.2)
            for i in range(rounds + 20):  # the first 20 are warm-up
                k = i % len(MODES)  # rotate the order so every mode sees every slot
                for mode in MODES[k:] + MODES[:k]:
                    time.sleep(gap_s)
                    t_start = clock()
                    # Both paths put a payload made just now (raw: a fresh copy of the bytes),
                    # so the sender's allocator and caches are in the same state at the put.
                    data = bytes(bytearray(raw_bytes)) if mode == "raw" else codec.encode(payload_msg)
                    t_put = clock()
                    pubs[mode].put(data, attachment=_STAMPS.pack(t_start, t_put))
                    sub.recv()  # the echo's ack
            pubs["stop"].put(b"", attachment=bytes(16))
            stamps = json.loads(sub.recv().payload.to_bytes())
    finally:
        try:
            child.wait(timeout=5)
        except subprocess.TimeoutExpired:
            child.kill()
    out = {}
    for mode in MODES:
        a = np.asarray([r[1:] for r in stamps if r[0] == mode], dtype=np.int64)[20:] * 1e-9  # in send order
        start, put, recv, copy, done, dec_cpu = a.T
        out[mode] = {"encode": put - start, "transit": recv - put, "copy": copy - recv, "decode": done - copy, "decode_cpu": dec_cpu,
                     "put_to_decoded": done - put, "state_to_decoded": done - start}
    return out | {"bytes": len(raw_bytes)}


def cold_times(fns: dict, rounds: int = 300, gap_s: float = 0.002) -> dict:
    """Median seconds of one call per function, each call alone after a ``gap_s`` sleep
    (caches cold, as for a 2 Hz message), the functions interleaved in rotating order."""
    names = list(fns)
    out = {k: [] for k in names}
    for i in range(rounds + 10):
        k = i % len(names)
        for name in names[k:] + names[:k]:
            time.sleep(gap_s)
            t0 = time.perf_counter_ns()
            fns[name]()
            if i >= 10:
                out[name].append(time.perf_counter_ns() - t0)
    return {k: float(np.median(v)) * 1e-9 for k, v in out.items()}


def crc_line(data: bytes) -> str:
    """The envelope's CRC-32 over ``data``: the codec's (ISA-L) against zlib's, hot and cold."""

    body = memoryview(data)[:-codec._CRC_LEN]
    fns = {"isal": lambda: codec.crc32(body), "zlib": lambda: zlib.crc32(body)}
    assert fns["isal"]() == fns["zlib"](), "the codec's CRC must be zlib's CRC-32"
    hot = {k: min(timeit.repeat(f, number=500, repeat=5)) / 500 for k, f in fns.items()}
    cold = cold_times(fns)
    return (f"The envelope CRC-32 over {len(body)} B (same bits as zlib's), hot / cold µs: ISA-L (the codec's) "
            f"{hot['isal'] * 1e6:.1f} / {cold['isal'] * 1e6:.1f}, zlib {hot['zlib'] * 1e6:.1f} / {cold['zlib'] * 1e6:.1f}.")


def cold_dpotrf_by_threads(P: np.ndarray, many: int, rounds: int = 300, gap_s: float = 0.002) -> dict:
    """Median seconds of the encode's Cholesky (LAPACK dpotrf of P) called alone after a
    ``gap_s`` sleep, with 1 BLAS thread and with ``many`` (OpenBLAS's default: one per
    core), interleaved."""

    ctl = ThreadpoolController()
    out = {1: [], many: []}
    for i in range(rounds + 10):
        for nt in ((1, many) if i % 2 else (many, 1)):
            with ctl.limit(limits=nt):
                time.sleep(gap_s)
                t0 = time.perf_counter_ns()
                dpotrf(P.T, lower=0, clean=0)
                dt = time.perf_counter_ns() - t0
            if i >= 10:
                out[nt].append(dt)
    return {nt: float(np.median(v)) * 1e-9 for nt, v in out.items()}


def measured_uplink(scenario: str, duration: float) -> dict | None:
    """Simulate ``scenario``, run it with ``zenvio fleet --fast``, read the per-agent bandwidth."""

    if not scenario:
        return None

    with tempfile.TemporaryDirectory() as d:
        rec, rep = Path(d) / "sim.mcap", Path(d) / "report.json"
        write_recording(rec, simulate(load_scenario(scenario, duration_s=duration), 0))
        subprocess.run([sys.executable, "-m", "zenvio.cli.fleet", "--input", str(rec), "--variant", "indp-slam", "--fast",
                        "-q", "--report", str(rep), "--workdir", str(Path(d) / "work")], check=True,
                       capture_output=True)
        report = json.loads(rep.read_text())
    rows = [{"id": a["id"], "total": a["bandwidth"]["sent_Bps"],
             "by_type": {k: v["sent_Bps"] for k, v in a["bandwidth"]["by_type"].items()}} for a in report["agents"]]
    types = sorted({k for r in rows for k in r["by_type"]})
    return {"agents": len(rows), "rows": rows, "types": types}


def block_ratios(lat: dict, blocks: int = 5) -> np.ndarray:
    """(blocks, 2) put -> decoded / raw and encode + put -> decoded / raw, medians over
    consecutive blocks of rounds (the same rounds of both modes): how steady the ratio is."""
    n = min(len(lat["raw"]["put_to_decoded"]), len(lat["codec"]["put_to_decoded"]))
    out = []
    for idx in np.array_split(np.arange(n), blocks):
        raw = np.median(lat["raw"]["put_to_decoded"][idx])
        out.append([np.median(lat["codec"][part][idx]) / raw for part in ("put_to_decoded", "state_to_decoded")])
    return np.asarray(out)


def latency_lines(lat: dict, rounds: int, gap_s: float = 0.002) -> list[str]:
    med = lambda mode, part: float(np.median(lat[mode][part])) * 1e6  # noqa: E731
    p90 = lambda mode, part: float(np.percentile(lat[mode][part], 90)) * 1e6  # noqa: E731
    mean = lambda mode, part: float(np.mean(lat[mode][part])) * 1e6  # noqa: E731
    raw = med("raw", "put_to_decoded")
    lines = ["", f"One way between two processes (peer, TCP loopback), {lat['bytes']} B, {rounds} rounds per path, "
             f"interleaved, {gap_s * 1e3:g} ms apart; both paths put a payload made just before (raw: a fresh copy); "
             "times from CLOCK_MONOTONIC stamps taken in both processes:", "",
             "| path | median µs | p90 µs | / raw |", "|---|---:|---:|---:|",
             f"| raw Zenoh: put → the echo has the bytes (same size) | {raw:.0f} | {p90('raw', 'put_to_decoded'):.0f} | 1.00 |"]
    for mode, what in (("codec", "StateSummary"), ("codecP", "StateSummary, receiver also reads `.covariance`")):
        for part, name in (("put_to_decoded", "put → decoded"), ("state_to_decoded", "encode + put → decoded")):
            lines.append(f"| {what}: {name} | {med(mode, part):.0f} | {p90(mode, part):.0f} | "
                         f"{med(mode, part) / raw:.2f} |")
    parts = (("encode", "encode (Cholesky of P inside)"), ("transit", "put → received"), ("copy", "payload copy"),
             ("decode", "decode"))
    lines += ["", "Where a StateSummary's one-way time goes (medians, µs): "
              + ", ".join(f"{name} {med('codec', part):.0f}" for part, name in parts)
              + f" (its CPU time {med('codec', 'decode_cpu'):.0f})"
              + f"; raw: transit {med('raw', 'transit'):.0f}, copy {med('raw', 'copy'):.0f}. Means, which add up: "
              + " + ".join(f"{mean('codec', part):.0f}" for part, _ in parts)
              + f" = {mean('codec', 'state_to_decoded'):.0f} (raw {mean('raw', 'transit'):.0f} + "
              f"{mean('raw', 'copy'):.0f} = {mean('raw', 'put_to_decoded'):.0f})."]
    br = block_ratios(lat)
    lines += ["", f"The same ratios over {len(br)} consecutive blocks of rounds: put → decoded "
              + ", ".join(f"{r:.2f}" for r in br[:, 0]) + "; with the encode " + ", ".join(f"{r:.2f}" for r in br[:, 1])
              + ".", "",
              f"Goal ≤ 1.5x raw, publish (the put of the encoded message) → decoded: "
              f"**{med('codec', 'put_to_decoded') / raw:.2f}x** "
              f"({'met' if med('codec', 'put_to_decoded') / raw <= 1.5 else 'NOT met'}). With the encode in front "
              f"(its Cholesky of P: see the codec table) {med('codec', 'state_to_decoded') / raw:.2f}x, "
              + ("also" if med("codec", "state_to_decoded") / raw <= 1.5 else "not") + " within 1.5x. "
              + f"Load average (1 min) at the end: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores. "
              + ("StateSummary decoder: compiled (protocol/_summary_fast)." if codec.FAST_STATE_DECODER else
                 "StateSummary decoder: pure Python (protocol/_summary_fast not built).")]
    return lines


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=1000)
    p.add_argument("--out", default="bench/results/protocol_wire.md")
    p.add_argument("--echo", type=int, help=argparse.SUPPRESS)
    p.add_argument("--scenario", default="ar_table", help="scenario of the measured fleet run ('' = skip)")
    p.add_argument("--duration", type=float, default=10.0, help="its duration, s")
    args = p.parse_args(argv)
    if args.echo:
        return echo_main(args.echo)

    lines = [f"Command: `.venv/bin/python -m bench.protocol_wire --rounds {args.rounds} --scenario {args.scenario} "
             f"--duration {args.duration:g}`", ""]
    with threadpool_limits(1):
        msgs = default_messages()
        lines += ["| message | bytes | encode µs | decode µs |", "|---|---:|---:|---:|"]
        sizes = {}
        for kind, msg in msgs.items():
            data = codec.encode(msg)
            sizes[kind] = len(data)
            n = 200 if len(data) < 50_000 else 50
            enc = min(timeit.repeat(lambda: codec.encode(msg), number=n, repeat=3)) / n
            dec = min(timeit.repeat(lambda: codec.decode(kind, data), number=n, repeat=3)) / n
            lines.append(f"| {kind} | {len(data)} | {enc * 1e6:.1f} | {dec * 1e6:.1f} |")
            if kind == "StateSummary":
                decP = min(timeit.repeat(lambda: codec.decode(kind, data).covariance, number=n, repeat=3)) / n
                lines.append(f"| StateSummary, decode + read `.covariance` | {len(data)} | | {decP * 1e6:.1f} |")
                cold = cold_times({"enc": lambda: codec.encode(msg), "dec": lambda: codec.decode(kind, data)})
                lines.append(f"| StateSummary, cold (one call after a 2 ms sleep, median) | {len(data)} | "
                             f"{cold['enc'] * 1e6:.1f} | {cold['dec'] * 1e6:.1f} |")
        lines += ["", crc_line(codec.encode(msgs["StateSummary"]))]
        uplink = {"StateSummary": sizes["StateSummary"] * STATE_HZ, "Keyframe": sizes["Keyframe"] * KEYFRAME_HZ,
                  "HistoryWindow": sizes["HistoryWindow"] / WINDOW_S}
        total = sum(uplink.values())
        lines += ["", f"Per-agent uplink at the default rates (state {STATE_HZ} Hz, keyframe {KEYFRAME_HZ} Hz, "
                  f"{WINDOW_S} s windows; {IMU_HZ:.0f} Hz IMU, {CAM_HZ:.0f} Hz camera, {M_FEATS} features): "
                  + ", ".join(f"{k} {v / 1e3:.1f} kB/s" for k, v in uplink.items())
                  + f" — total **{total / 1e3:.1f} kB/s** (goal ≤ 100 kB/s: {'met' if total <= 100e3 else 'NOT met'})."]
        measured = measured_uplink(args.scenario, args.duration)
        if measured:
            lines += ["", f"Measured in a real `zenvio fleet` run ({args.scenario}, {args.duration:.0f} s, "
                      f"{measured['agents']} agents, indp-slam, default rates), uplink per agent per second of sensor time:",
                      "", "| agent | total kB/s | " + " | ".join(measured["types"]) + " |",
                      "|---|---:|" + "---:|" * len(measured["types"])]
            for row in measured["rows"]:
                lines.append(f"| {row['id']} | {row['total'] / 1e3:.1f} | "
                             + " | ".join(f"{row['by_type'].get(k, 0) / 1e3:.1f}" for k in measured["types"]) + " |")
        P = msgs["StateSummary"].covariance
        chol = cold_dpotrf_by_threads(P, os.cpu_count() or 2)
        lines += ["", f"The encode's Cholesky alone (dpotrf, n = {P.shape[0]}), cold (after a 2 ms sleep, median): "
                  + ", ".join(f"{nt} BLAS thread{'s' if nt > 1 else ''} {v * 1e6:.1f} µs" for nt, v in chol.items())
                  + " (agents run with 1: `zenvio fleet` sets OMP/OPENBLAS_NUM_THREADS=1)."]
        lat = latency(args.rounds, msgs["StateSummary"])
        lines += latency_lines(lat, args.rounds)
    text = "\n".join(lines) + "\n"
    print(text)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("# Wire protocol benchmark\n\n" + text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
