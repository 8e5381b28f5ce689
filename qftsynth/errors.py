"""Exceptions raised by qftsynth.

``QFTError`` is the root; ``SpecError`` is bad input (a spec file, a design
file, an argument); ``InfeasibleError`` says that bounds cannot be met.
"""

from __future__ import annotations

__all__ = ["QFTError", "SpecError", "InfeasibleError"]


class QFTError(Exception):
    """Base class of every error qftsynth raises on purpose."""


class SpecError(QFTError, ValueError):
    """Bad input: the message names the file, the table and the key.

    Parameters
    ----------
    message : str
        What is wrong and, where it helps, how to fix it.
    file : str, optional
        The input file.
    table : str, optional
        TOML table path, e.g. ``"plant.parameters.k"``, shown as
        ``[plant.parameters.k]``; an entry of an array of tables is counted as the
        user counts it, from 1, and shown as written: ``"[[specs]] #3"``
        (:func:`qftsynth.io.spec.entry_table`).
    key : str, optional
        The offending key inside ``table``.
    """

    def __init__(self, message: str, *, file: str | None = None,
                 table: str | None = None, key: str | None = None) -> None:
        self.message = message
        self.file = file
        self.table = table
        self.key = key
        super().__init__(self._format())

    def _format(self) -> str:
        where = []
        if self.file:
            where.append(str(self.file))
        if self.table:  # an array-of-tables entry ("[[specs]] #3 ...") shows as it is
            where.append(self.table if self.table.startswith("[[") else f"[{self.table}]")
        if self.key:
            where.append(f"key '{self.key}'")
        prefix = ": ".join([" ".join(where)]) if where else ""
        return f"{prefix}: {self.message}" if prefix else self.message

    def located(self, *, file: str | None = None, table: str | None = None,
                key: str | None = None) -> SpecError:
        """Return a copy with missing location fields filled in."""
        return SpecError(self.message, file=self.file or file,
                         table=self.table or table, key=self.key or key)


class InfeasibleError(QFTError):
    """The specifications cannot be met (by any controller, or by the structure searched)."""
