"""The bench's progress line on stderr."""

from __future__ import annotations

import sys
import time


class Progress:
    """One-line progress bar on stderr: what runs, how many are done and left."""

    def __init__(self, total: int, quiet: bool = False) -> None:
        self.total, self.done, self.t0, self.quiet = total, 0, time.perf_counter(), quiet

    def show(self, what: str) -> None:
        if self.quiet:
            return
        el = time.perf_counter() - self.t0
        bar = "#" * int(30 * self.done / max(1, self.total))
        print(f"\r[{bar:30s}] {self.done}/{self.total} {el:6.0f} s  {what[:60]:60s}", end="", file=sys.stderr, flush=True)

    def tick(self) -> None:
        self.done += 1

    def close(self) -> None:
        if not self.quiet:
            print(file=sys.stderr)
