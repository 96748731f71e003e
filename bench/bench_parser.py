"""Parser and transport throughput: `python bench/bench_parser.py` (prints figures; not a test).

- lines/s of `parse_lines` on the real fixtures, and on 1,000,000 simulated lines per format (made with
  format_line), side by side with `csiread.ESP32` on the same ESP32-CSI-Tool lines (csiread reads a file);
- frames/s through SensorClient from three SensorServers on 127.0.0.1 with a lockstep SimClock.
Best of `--repeat` runs, since the machine may be shared.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from collector.clock import SimClock  # noqa: E402
from collector.csi.frame import CSI_TOOL, FORMATS, CsiFrame  # noqa: E402
from collector.csi.parse import format_line, parse_lines  # noqa: E402
from collector.sensors.client import SensorClient  # noqa: E402
from collector.sensors.server import SensorServer  # noqa: E402

FIXTURES = Path("/work/shared/fixtures/csi")


def best(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def simulated_lines(fmt: str, n: int) -> list[str]:
    rng = np.random.default_rng(0)
    base = []
    for k in range(64):
        csi = (rng.integers(-40, 40, 52) + 1j * rng.integers(-40, 40, 52)).astype(np.complex64)
        frame = CsiFrame(sensor_id=1, seq=k, host_time=k / 50, timestamp=k * 20000, rssi=-57, noise_floor=-96,
                         agc_gain=57, fft_gain=-55, channel=11, secondary_channel=0, cwb=0, first_word_invalid=True,
                         csi=csi, raw=np.zeros(0, np.int8), fmt="synthetic")
        base.append(format_line(frame, fmt))
    return (base * (n // len(base) + 1))[:n]


def csiread_rate(lines: list[str], repeat: int) -> float | None:
    try:
        import csiread
    except ImportError:
        return None
    with tempfile.NamedTemporaryFile("w", suffix=".csv", delete=False) as f:
        f.write("\n".join(lines) + "\n")
        path = f.name
    try:
        def run() -> None:
            data = csiread.ESP32(path, if_report=False)
            data.read()
        return len(lines) / best(run, repeat)
    finally:
        Path(path).unlink()


def udp_rate(n: int) -> float:
    clock = SimClock()
    servers = {sid: SensorServer(sid, lambda seq, t: sim_frame(seq), clock) for sid in (1, 2, 3)}
    client = SensorClient({sid: s.address for sid, s in servers.items()}, clock)
    try:
        t = time.perf_counter()
        result = client.capture("bench", n, 50.0, timeout_s=n / 50.0 + 10)
        dt = time.perf_counter() - t
        return sum(st.frames for st in result.stats.values()) / dt
    finally:
        client.close()
        for s in servers.values():
            s.close()


_SIM = simulated_lines(CSI_TOOL, 1)


def sim_frame(seq: int) -> CsiFrame:
    from collector.csi.parse import parse_line
    frame = parse_line(_SIM[0])
    frame.agc_gain, frame.fft_gain = 57, -55
    return frame


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lines", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--udp-frames", type=int, default=500)
    args = ap.parse_args()

    print("real fixtures (lines/s, parse_lines):")
    for path in sorted(FIXTURES.glob("*.csv")):
        text = path.read_text()
        n = len(text.splitlines()) - 1
        print(f"  {path.name:32s} {n:>6d} rows  {n / best(lambda text=text: parse_lines(text), args.repeat):>12,.0f}")

    tool_rows = FIXTURES.joinpath("esp32-csi-tool_example.csv").read_text().splitlines()[1:]
    tool_lines = (tool_rows * (args.lines // len(tool_rows) + 1))[: args.lines]
    theirs = csiread_rate(tool_lines, args.repeat)
    print(f"\nESP32-CSI-Tool fixture rows repeated to {len(tool_lines):,} lines:")
    if theirs:
        print(f"  csiread.ESP32           {theirs:>12,.0f} lines/s")
    for threads in (1, 2):
        ours = len(tool_lines) / best(lambda threads=threads: parse_lines(tool_lines, threads=threads), args.repeat)
        ratio = f"   ratio {ours / theirs:.2f}x" if theirs else ""
        print(f"  parse_lines threads={threads} {ours:>12,.0f} lines/s{ratio}")

    print(f"\nsimulated lines ({args.lines:,} per format, format_line):")
    for fmt in FORMATS:
        lines = simulated_lines(fmt, args.lines)
        rate = len(lines) / best(lambda lines=lines: parse_lines(lines), args.repeat)
        extra = ""
        if fmt == CSI_TOOL and theirs:
            cr = csiread_rate(lines, args.repeat)
            extra = f"   csiread.ESP32 {cr:,.0f} lines/s, ratio {rate / cr:.2f}x"
        print(f"  {fmt:12s} {rate:>12,.0f} lines/s{extra}")
        del lines

    print(f"\nUDP: 3 SensorServers -> SensorClient, {args.udp_frames} frames each, SimClock lockstep:")
    print(f"  {udp_rate(args.udp_frames):,.0f} frames/s received (all sensors together)")


if __name__ == "__main__":
    main()
