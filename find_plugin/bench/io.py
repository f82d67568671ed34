"""``find-plugin bench io``: software overhead per measurement through the full Instrument stack.

One measurement = move the stage to a point (one ``MOV`` line), wait on target (``ONT?``
polls), count one dwell on the SR400 (``CR``, ``CS``, ``SS`` polls, ``QA``). The simulator's
clock is simulated, so settle and dwell time cost no wall time: what is measured is the
software path alone (driver, PyMeasure adapter, emulator parsing, and for TCP the loopback
socket). Two transports: the in-process adapter and the loopback TCP server through pyserial's
``socket://`` URL, exactly as with hardware.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from .report import add_output_arguments, add_seed_argument, markdown_table, publish


def _stack(transport: str, seed: int):
    """Return (stage, counter, closers) for ``transport`` "in-process" or "tcp"."""
    from ..instruments.gcs_stage import GCSStage
    from ..instruments.pi_gcs import PIGCSController, open_gcs
    from ..instruments.sr400 import SR400, open_sr400
    from ..instruments.sr400_counter import SR400Counter
    from ..sim.microscope import SimulatedMicroscope
    from ..sim.server import serve_microscope

    scope = SimulatedMicroscope("default", seed=seed)
    closers = []
    if transport == "in-process":
        controller = PIGCSController(scope.stage_adapter())
        sr400 = SR400(scope.counter_adapter())
    else:
        servers = serve_microscope(scope, 0, 0)
        closers += [s.close for s in servers]
        controller = open_gcs(f"socket://127.0.0.1:{servers[0].port}")
        sr400 = open_sr400(f"socket://127.0.0.1:{servers[1].port}")
    stage = GCSStage(controller, sleep=scope.clock.sleep, monotonic=scope.clock.now)
    counter = SR400Counter(sr400, connect=True, dwell_s=1e-3)
    closers = [counter.close, stage.close, *closers]
    return scope, stage, counter, closers


def measure(transport: str, n: int, seed: int = 0, dwell_s: float = 1e-3) -> dict:
    """Return overhead statistics (ms per measurement) over ``n`` measurements."""
    scope, stage, counter, closers = _stack(transport, seed)
    try:
        rng = np.random.default_rng(seed)
        centre = stage.position_um()
        points = centre + rng.normal(0, 0.1, (n, 3))
        counter.rate_cps(dwell_s)  # warm up
        move_ms, count_ms = np.empty(n), np.empty(n)
        sim0 = scope.clock.now()
        for i, p in enumerate(points):
            t0 = time.perf_counter()
            stage.move_to_um(p)
            if not stage.wait_on_target(1.0):
                raise RuntimeError("stage did not settle")
            t1 = time.perf_counter()
            counter.rate_cps(dwell_s)
            t2 = time.perf_counter()
            move_ms[i], count_ms[i] = (t1 - t0) * 1e3, (t2 - t1) * 1e3
        sim_s = scope.clock.now() - sim0
    finally:
        for close in closers:
            close()
    total = move_ms + count_ms
    return {
        "transport": transport, "measurements": n,
        "mean (ms)": float(total.mean()), "median (ms)": float(np.median(total)),
        "p95 (ms)": float(np.percentile(total, 95)),
        "move + wait (ms)": float(move_ms.mean()), "count (ms)": float(count_ms.mean()),
        "simulated s per measurement": sim_s / n,
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``bench io`` options."""
    add_output_arguments(parser, "table")
    parser.add_argument("-n", "--measurements", type=int, default=2000,
                        help="measurements per transport (default 2000)")
    parser.add_argument("--quick", action="store_true",
                        help="200 measurements per transport (a few seconds)")
    add_seed_argument(parser, 0, "simulator seed")


def run(args: argparse.Namespace) -> int:
    """Run ``bench io`` from parsed arguments."""
    n = 200 if args.quick else args.measurements
    if n < 10:
        raise SystemExit("--measurements must be >= 10")
    rows = [measure(t, n, args.seed) for t in ("in-process", "tcp")]
    text = "\n".join([
        "# `find-plugin bench io`", "",
        "Software overhead per measurement (move, wait on target, count one dwell), simulated "
        "settle and dwell excluded. Targets: in-process <= 0.5 ms, TCP <= 3 ms.", "",
        markdown_table(rows)])
    publish(text, {"seed": args.seed, "io": rows}, args.json, args.markdown)
    return 0
