"""The method grid: which ``localize`` settings a study compares, as data.

A *variant* is one localization setting: the keyword arguments of one
:func:`zframe.localization.localize` call (``method="line-fit", centre_method="flip"``).
The grid is the product of a few *axes*, each a ``localize`` keyword with the values
compared. :data:`METHOD_GRID` is the whole grid; a study's condition takes all of it
(:func:`grid`) or a slice of it (``grid(centre_method="flip")``).

Adding a dimension is one line in :data:`METHOD_GRID`; the ``robust`` axis (the
outlier-rejecting wrapper around the solver, ``localize(robust=...)``) was added as::

    Axis("robust", (True, False), ("robust", "plain")),

Every study that uses :func:`grid` then runs it, ``results.csv`` gains a column named
for the keyword, and the report names the variants ``multi-slice/robust/flip`` and so on.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any, Mapping

__all__ = ["Axis", "Variant", "METHOD_GRID", "grid", "axis_keywords", "variant_sort_key"]


@dataclass(frozen=True)
class Axis:
    """One dimension of the method grid.

    Attributes
    ----------
    keyword : str
        The :func:`zframe.localization.localize` keyword this axis sets; also the
        ``results.csv`` column that records it.
    values : tuple
        The values compared, in report order; the first is ``localize``'s default (a
        ``results.csv`` written before the axis existed reads as that value).
    labels : tuple of str, optional
        How each value is named in tables (default: ``str(value)``).
    """

    keyword: str
    values: tuple
    labels: tuple[str, ...] | None = None

    def __post_init__(self):
        if not self.values:
            raise ValueError(f"axis {self.keyword!r} has no values")
        if self.labels is not None and len(self.labels) != len(self.values):
            raise ValueError(f"axis {self.keyword!r}: {len(self.labels)} labels for {len(self.values)} values")

    def label(self, value) -> str:
        """Name of ``value`` in tables."""
        if self.labels is not None and value in self.values:
            return self.labels[self.values.index(value)]
        return str(value)


#: The dimensions of the method grid, in naming order.
METHOD_GRID: tuple[Axis, ...] = (
    Axis("method", ("multi-slice", "line-fit", "single-image")),
    Axis("robust", (True, False), ("robust", "plain")),
    Axis("centre_method", ("flip", "centroid")),
)


def axis_keywords() -> tuple[str, ...]:
    """The ``localize`` keywords of the grid (also ``results.csv`` columns), in order."""
    return tuple(a.keyword for a in METHOD_GRID)


def _axis(keyword: str) -> Axis:
    for a in METHOD_GRID:
        if a.keyword == keyword:
            return a
    raise ValueError(f"no method-grid axis {keyword!r}; axes: {', '.join(axis_keywords())}")


@dataclass(frozen=True)
class Variant:
    """One point of the method grid: the ``localize`` keywords of one localization.

    Attributes
    ----------
    settings : tuple of (str, value)
        ``(keyword, value)`` for every axis of :data:`METHOD_GRID`, in grid order.

    Examples
    --------
    >>> v = grid(method="line-fit", robust=True, centre_method="flip")[0]
    >>> v.name, v.kwargs
    ('line-fit/robust/flip', {'method': 'line-fit', 'robust': True, 'centre_method': 'flip'})
    """

    settings: tuple[tuple[str, Any], ...]

    @property
    def kwargs(self) -> dict[str, Any]:
        """Keyword arguments for ``localize``."""
        return dict(self.settings)

    def __getitem__(self, keyword: str):
        return self.kwargs[keyword]

    @property
    def name(self) -> str:
        """The values' labels joined by ``/`` (``"multi-slice/robust/flip"``)."""
        return "/".join(_axis(k).label(v) for k, v in self.settings)

    @classmethod
    def from_row(cls, row: Mapping) -> Variant:
        """The variant of a ``results.csv`` row (its axis columns). A column missing from
        a file written before its axis existed takes the axis's first value (the
        ``localize`` default)."""
        return cls(tuple((a.keyword, row.get(a.keyword, a.values[0])) for a in METHOD_GRID))


def grid(**fixed) -> tuple[Variant, ...]:
    """Variants of :data:`METHOD_GRID`, with some axes restricted.

    Parameters
    ----------
    **fixed
        ``keyword=value`` or ``keyword=(value, ...)``: keep only these values of that
        axis (in the given order). Axes not named take all their values.

    Returns
    -------
    tuple of Variant
        The product, the first axis varying slowest.

    Raises
    ------
    ValueError
        An unknown axis keyword or a value that axis does not have.

    Examples
    --------
    >>> [v.name for v in grid(robust=True, centre_method="flip")]
    ['multi-slice/robust/flip', 'line-fit/robust/flip', 'single-image/robust/flip']
    >>> len(grid())
    12
    """
    choices = []
    for key in fixed:
        _axis(key)
    for a in METHOD_GRID:
        want = fixed.get(a.keyword, a.values)
        want = tuple(want) if isinstance(want, (tuple, list)) else (want,)
        bad = [v for v in want if v not in a.values]
        if bad:
            raise ValueError(f"axis {a.keyword!r} has no value {bad[0]!r}; values: {a.values}")
        choices.append([(a.keyword, v) for v in want])
    return tuple(Variant(tuple(p)) for p in itertools.product(*choices))


def variant_sort_key(row: Mapping) -> tuple:
    """Sort key of a row's variant: each axis by its grid order (unknown values last)."""
    key = []
    for a in METHOD_GRID:
        v = row[a.keyword]
        key += [a.values.index(v) if v in a.values else len(a.values), str(v)]
    return tuple(key)
