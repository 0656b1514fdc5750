"""Progress of a batch on the terminal: jobs done / running / failed and events per second.

Workers report to one Ray actor (no CPU reserved) through a :class:`Reporter`, at most twice a
second; the driver reads it and draws one updating line on a TTY, or plain lines (one per
finished job, one status line every :data:`PLAIN_EVERY_S`) otherwise.
"""

from __future__ import annotations

import sys
import time

#: Seconds between status lines when stderr is not a TTY.
PLAIN_EVERY_S = 10.0
#: Seconds between two reports of one worker.
REPORT_EVERY_S = 0.5


class _Tracker:
    """Actor state: the jobs running now and the events processed so far (all workers)."""

    def __init__(self):
        self.running: set[str] = set()
        self.events = 0

    def start(self, name: str) -> None:
        self.running.add(name)

    def add(self, n: int) -> None:
        self.events += int(n)

    def stop(self, name: str) -> None:
        self.running.discard(name)

    def snapshot(self) -> tuple[int, int]:
        return len(self.running), self.events


class Tracker:
    """Handle on the tracker actor, passed to the tasks (picklable)."""

    def __init__(self, actor):
        self.actor = actor

    def reporter(self, name: str) -> "Reporter":
        return Reporter(self.actor, name)


class Reporter:
    """``progress(events_done)`` callback of one job: cumulative counts within a pass (a value
    below the previous one starts a new pass, as flow then VO do)."""

    def __init__(self, actor, name: str):
        self.actor, self.name = actor, name
        self.last = self.unsent = 0
        self.t = time.monotonic()
        actor.start.remote(name)

    def __call__(self, done: int) -> None:
        self.unsent += done - self.last if done >= self.last else done
        self.last = done
        now = time.monotonic()
        if now - self.t >= REPORT_EVERY_S:
            self.actor.add.remote(self.unsent)
            self.unsent, self.t = 0, now

    def close(self) -> None:
        if self.unsent:
            self.actor.add.remote(self.unsent)
        self.unsent = 0
        self.actor.stop.remote(self.name)


def make_tracker() -> Tracker:
    import ray
    return Tracker(ray.remote(num_cpus=0)(_Tracker).remote())


class ProgressLine:
    """The driver's view: ``draw(pending)`` as the batch goes, ``finished(job, status, error)``
    per job, ``close()`` at the end."""

    def __init__(self, total: int, tracker: Tracker, enabled: bool | None = None, log=None):
        self.total, self.tracker = total, tracker
        self.tty = sys.stderr.isatty() if enabled is None else bool(enabled)
        self.log = log or (lambda m: print(m, file=sys.stderr, flush=True))
        self.n_done = self.n_failed = 0
        self.t0 = self.t_rate = self.t_plain = time.monotonic()
        self.running = 0
        self.events = self.events_rate = 0
        self.rate = 0.0

    def _poll(self) -> None:
        import ray
        try:
            self.running, events = ray.get(self.tracker.actor.snapshot.remote(), timeout=2)
        except Exception:  # noqa: BLE001 -- a slow actor only delays the line
            return
        now = time.monotonic()
        if now - self.t_rate >= 1.0:
            self.rate = (events - self.events_rate) / (now - self.t_rate)
            self.events_rate, self.t_rate = events, now
        self.events = events

    def _text(self) -> str:
        return (f"batch: {self.n_done + self.n_failed}/{self.total} jobs finished "
                f"({self.n_failed} failed), {self.running} running, "
                f"{self.rate / 1e6:.2f} M events/s, {time.monotonic() - self.t0:.0f} s")

    def draw(self, pending: int) -> None:
        self._poll()
        if self.tty:
            print("\r\033[K" + self._text(), end="", file=sys.stderr, flush=True)
        elif time.monotonic() - self.t_plain >= PLAIN_EVERY_S:
            self.t_plain = time.monotonic()
            self.log(self._text())

    def finished(self, job, status: str, error: str | None) -> None:
        if status == "done":
            self.n_done += 1
        else:
            self.n_failed += 1
        msg = f"batch: {status} {job.name}/{job.hash} [{job.label}]" + (f": {error}" if error else "")
        if self.tty:
            print("\r\033[K", end="", file=sys.stderr)
        self.log(msg)

    def close(self) -> None:
        self._poll()
        el = time.monotonic() - self.t0
        if self.tty:
            print("\r\033[K", end="", file=sys.stderr)
        self.log(f"batch: {self.n_done + self.n_failed}/{self.total} jobs in {el:.1f} s, "
                 f"{self.events / max(el, 1e-9) / 1e6:.2f} M events/s overall")
