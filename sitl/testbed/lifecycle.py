"""``with`` for the parts of the testbed that are started and stopped (namespaces, stacks)."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Self


class StartStop(ABC):
    """Context manager: :meth:`start` on entry, :meth:`stop` on exit.

    A :meth:`start` that fails half-way is followed by :meth:`stop` before the
    error goes on, so :meth:`stop` must undo any part of :meth:`start` (and
    never raise).
    """

    @abstractmethod
    def start(self) -> None:
        """Bring it up."""

    @abstractmethod
    def stop(self) -> None:
        """Tear down whatever :meth:`start` brought up, however far it got."""

    def __enter__(self) -> Self:
        try:
            self.start()
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
