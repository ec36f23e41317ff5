"""Where the SP's report path spends its time: one load level under py-spy.

    python bench/profile_reports.py [--transport websocket|rest] [--vehicles N]
        [--duration S] [--database-url URL] --out FILE

Serves the SP as ``bench/service.py`` does (same uvicorn flags), attaches ``py-spy record``
to it (``pip install py-spy``; collapsed stacks per thread, idle samples kept), plays one level with
``bench/loadgen.py`` and prints the heaviest frames (self and inclusive share of samples).
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import subprocess
import sys
import time
from pathlib import Path

from service import RATE_HZ, line, play, register

from sim_client.embedded import embedded_server


def top(collapsed: Path, count: int = 40) -> None:
    inclusive: collections.Counter[str] = collections.Counter()
    own: collections.Counter[str] = collections.Counter()
    total = 0
    for row in collapsed.read_text().splitlines():
        stack, _, n = row.rpartition(" ")
        if not n.isdigit():  # a frame name broken over lines by its source
            continue
        frames = stack.split(";")
        total += int(n)
        own[frames[-1]] += int(n)
        for frame in set(frames):
            inclusive[frame] += int(n)
    print(f"{total} samples; self:")
    for frame, n in own.most_common(count):
        print(f"  {100 * n / total:5.1f}%  {frame}")
    print("inclusive:")
    for frame, n in inclusive.most_common(count):
        print(f"  {100 * n / total:5.1f}%  {frame}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--transport", default="websocket")
    parser.add_argument("--vehicles", type=int, default=300)
    parser.add_argument("--duration", type=float, default=15.0)
    parser.add_argument("--database-url")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    unlimited = {"CCC_WS_MESSAGES_PER_S": "1000", "CCC_WS_BURST": "1000", "CCC_ENVIRONMENT": "test"}
    epoch = time.time()
    with embedded_server(database_url=args.database_url, environment=unlimited) as sp:
        tokens = asyncio.run(register(sp.url, sp.operator_token, args.vehicles, f"p{int(epoch)}-"))
        spy = subprocess.Popen(
            [
                Path(sys.executable).parent / "py-spy",
                "record",
                "--pid",
                str(sp.pid),
                "--rate",
                "200",
                "--format",
                "raw",
                "--output",
                str(args.out),
                "--nonblocking",
                "--threads",
                "--idle",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        time.sleep(1.0)
        spec = {
            "url": sp.url,
            "server_pid": sp.pid,
            "transport": args.transport,
            "vehicles": [(v, t, i) for i, (v, t) in enumerate(tokens.items())],
            "count": args.vehicles,
            "rate_hz": RATE_HZ,
            "duration_s": args.duration,
            "time_offset_s": time.time() - epoch,
        }
        print(line("sp", play(spec, 1)), flush=True)
        spy.send_signal(2)
        spy.wait(timeout=60)
    top(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
