"""A progress line now and then for unattended PCG solves (``--quiet``, ``nohup``): the
PCG's progress sink when the bars are off."""
from __future__ import annotations

import time

__all__ = ["HEARTBEAT_S", "Heartbeat", "pcg_progress", "resumed_at"]

#: seconds of PCG between two heartbeat lines
HEARTBEAT_S = 300.0


class Heartbeat:
    """tqdm-like sink of the PCG solvers (``update``, ``set_postfix``, ``close``) that
    writes one line through ``log`` when at least ``every_s`` seconds (default
    :data:`HEARTBEAT_S`) have passed since the start or the last line: the iteration, the
    solver's postfix (largest relative residual, active systems) and the seconds per
    iteration so far. A solve resumed from a checkpoint (:meth:`resume`) counts its
    iterations from the checkpoint's and times only those of this run. ``clock``: seconds,
    monotonic (for tests)."""

    def __init__(self, log, desc: str, total: int, every_s: float | None = None,
                 clock=time.perf_counter):
        self.log, self.desc, self.total = log, desc, int(total)
        self.every_s = HEARTBEAT_S if every_s is None else float(every_s)
        self.clock = clock
        self.t0 = self.last = clock()
        self.n = self.n0 = 0

    def resume(self, n: int) -> None:
        """The solve resumes at iteration ``n`` (done by an earlier run)."""
        self.n = self.n0 = int(n)

    def update(self, n: int = 1) -> None:
        self.n += n

    def set_postfix(self, **postfix) -> None:
        now = self.clock()
        if now - self.last < self.every_s or self.n == self.n0:
            return
        self.last = now
        extra = "".join(f", {k} {v}" for k, v in postfix.items())
        since = f" (resumed at {self.n0})" if self.n0 else ""
        self.log(f"  {self.desc}: iteration {self.n} of at most {self.total}{since}{extra}; "
                 f"{(now - self.t0) / (self.n - self.n0):.1f} s per iteration, "
                 f"{now - self.t0:.0f} s so far")

    def close(self) -> None:
        pass


def pcg_progress(total: int, desc: str, progress: bool, heartbeat=None):
    """The PCG's progress sink: a tqdm bar when ``progress``, else a :class:`Heartbeat`
    through ``heartbeat`` (a log callable) when given, else a disabled bar."""
    if not progress and heartbeat is not None:
        return Heartbeat(heartbeat, desc, total)
    from tqdm import tqdm
    return tqdm(total=total, desc=desc, unit="it", disable=not progress, leave=False)


def resumed_at(progress, n: int) -> None:
    """Tell a PCG's progress sink (None, a :class:`Heartbeat` or a tqdm bar) that the solve
    resumes from a checkpoint at iteration ``n``: the iterations it reports are then the
    solve's, not this run's."""
    if progress is None or n <= 0:
        return
    if isinstance(progress, Heartbeat):
        progress.resume(n)
    else:
        progress.update(int(n))
