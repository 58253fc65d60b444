"""Progress meters for the package's long Python loops (training, sampled-data runs, the region).

One abstraction, passed as an argument, after diffrax's ``progress_meter=``: a loop calls
``meter.start(total, desc, unit)`` once and gets a :class:`Progress` to ``update`` and ``close``
(or use as a context manager). :class:`NoProgressMeter` shows nothing; :class:`TqdmProgressMeter`
shows a tqdm bar. ``progress=True``/``False`` in the public functions means one or the other
(:func:`as_progress_meter`).
"""

from __future__ import annotations

import abc
from typing import Any

__all__ = [
    "AbstractProgressMeter",
    "NoProgressMeter",
    "Progress",
    "TqdmProgressMeter",
    "as_progress_meter",
]


class Progress:
    """A started meter: ``update(n, **postfix)`` after each unit of work, ``close()`` at the end."""

    def update(self, n: int = 1, **postfix: Any) -> None:
        """Advance by ``n`` units; ``postfix`` (name → value) is shown beside the bar if any."""

    def close(self) -> None:
        """Finish the meter (idempotent)."""

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class AbstractProgressMeter(abc.ABC):
    """Makes a :class:`Progress` for a loop of ``total`` units."""

    @abc.abstractmethod
    def start(self, total: int, desc: str, unit: str = "it", initial: int = 0) -> Progress:
        """A meter for ``total`` units (``initial`` already done, e.g. on resume)."""


class NoProgressMeter(AbstractProgressMeter):
    """Shows nothing."""

    def start(self, total: int, desc: str, unit: str = "it", initial: int = 0) -> Progress:
        return Progress()


class _TqdmProgress(Progress):
    def __init__(self, bar):
        self._bar = bar

    def update(self, n: int = 1, **postfix: Any) -> None:
        if postfix:
            self._bar.set_postfix(postfix, refresh=False)
        self._bar.update(n)

    def close(self) -> None:
        self._bar.close()


class TqdmProgressMeter(AbstractProgressMeter):
    """A tqdm bar (``tqdm.auto``: a widget in notebooks, text in a terminal)."""

    def start(self, total: int, desc: str, unit: str = "it", initial: int = 0) -> Progress:
        from tqdm.auto import tqdm

        return _TqdmProgress(tqdm(total=total, desc=desc, unit=unit, initial=initial))


def as_progress_meter(progress: bool | AbstractProgressMeter | None) -> AbstractProgressMeter:
    """``True`` → :class:`TqdmProgressMeter`, ``False``/``None`` → :class:`NoProgressMeter`, a
    meter → itself; anything else is a TypeError."""
    if isinstance(progress, AbstractProgressMeter):
        return progress
    if progress is None or progress is False:
        return NoProgressMeter()
    if progress is True:
        return TqdmProgressMeter()
    raise TypeError(
        f"progress must be True, False or an AbstractProgressMeter; got {type(progress).__name__}."
    )
