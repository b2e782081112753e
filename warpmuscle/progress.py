"""Progress bars for the long steps (preprocessing, sweep frames, sweep cells), via tqdm.

Bars are drawn on stderr only when it is a terminal and ``quiet`` is false; otherwise every helper
here is a no-op, so library code can always call them.
"""

from __future__ import annotations

import sys

__all__ = ["enabled", "bar", "callback"]


def enabled(quiet: bool = False, stream=None) -> bool:
    """Whether bars are drawn: not ``quiet`` and ``stream`` (default stderr) is a TTY."""
    if quiet:
        return False
    stream = sys.stderr if stream is None else stream
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


class _NullBar:
    """What :func:`bar` returns when bars are off: accepts every call, draws nothing."""

    n = 0
    total = None

    def update(self, n=1):
        self.n += n

    def set_description(self, *a, **k):
        pass

    def set_postfix_str(self, *a, **k):
        pass

    def reset(self, total=None):
        self.n, self.total = 0, total

    def write(self, msg):
        pass

    def close(self):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def bar(total=None, desc: str | None = None, unit: str = "it", *, quiet: bool = False, leave: bool = True,
        position: int | None = None):
    """A tqdm bar on stderr (or a silent stand-in when :func:`enabled` is false). Use as a context
    manager or call ``.close()``."""
    if not enabled(quiet):
        b = _NullBar()
        b.total = total
        return b
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit=unit, leave=leave, position=position, file=sys.stderr,
                dynamic_ncols=True, smoothing=0.1)


class _LazyBar:
    """A bar drawn from the first progress report on (so steps that report nothing draw nothing)."""

    def __init__(self, desc, unit, leave):
        self.desc, self.unit, self.leave = desc, unit, leave
        self.bar = None

    def __call__(self, k, n, *rest):
        if self.bar is None:
            self.bar = bar(n, self.desc, self.unit, leave=self.leave)
        elif self.bar.total != n:
            self.bar.reset(total=n)
        self.bar.update(k - self.bar.n)
        if rest:
            self.bar.set_postfix_str(str(rest[0]), refresh=False)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def callback(desc: str, unit: str = "it", *, quiet: bool = False, leave: bool = False):
    """A ``progress(k, n, *rest)`` callback (the signature of ``preprocess_scene`` and
    ``simulate_sweep``) driving one bar, drawn from its first call; returns (callback or None,
    an object to ``.close()`` when the step is over)."""
    if not enabled(quiet):
        return None, _NullBar()
    cb = _LazyBar(desc, unit, leave)
    return cb, cb
