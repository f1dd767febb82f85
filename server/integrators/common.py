"""Helpers shared by the integrator method files."""

from __future__ import annotations

import time
from collections.abc import Iterator, Mapping
from typing import TYPE_CHECKING

import numpy as np
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.server.integrators.base import Diagnostic, StepContext, StepReport, StepResult
from parscale.server.models.heat import Boundary
from parscale.server.validation import row_block

if TYPE_CHECKING:
    from parscale.server.integrators.base import BatchIntegrator


def phi_functions(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return ``exp(x)``, ``phi1(x) = (e^x - 1)/x`` and ``phi2(x) = (e^x - 1 - x)/x^2``.

    Accurate for all ``x <= 0`` including ``x -> 0`` (Taylor series below 1e-3).
    """
    x = np.asarray(x, float)
    small = np.abs(x) < 1e-3
    xs = np.where(small, 1.0, x)
    em1 = np.expm1(xs)
    x2 = x * x
    x3 = x2 * x  # not x**3: numpy's pow for exponent 3 is ~100x slower
    phi1 = np.where(small, 1.0 + x / 2 + x2 / 6 + x3 / 24, em1 / xs)
    phi2 = np.where(small, 0.5 + x / 6 + x2 / 24 + x3 / 120, (em1 - xs) / (xs * xs))
    return np.exp(x), phi1, phi2


def group_rows(*columns: np.ndarray) -> tuple[np.ndarray, list[slice | np.ndarray]]:
    """Group the rows whose values in all ``columns`` (1-D, length n) are exactly equal.

    Returns the unique key rows (shape (c, k)) and, per key, the rows holding it: a
    slice when they are a block (:func:`~parscale.server.validation.row_block`). The
    all-equal case costs two reductions per column and no sort.
    """
    n = columns[0].shape[0]
    if n == 0:
        return np.empty((0, len(columns))), []
    if all(np.minimum.reduce(c) == np.maximum.reduce(c) for c in columns):
        return np.array([[c[0] for c in columns]]), [slice(0, n)]
    keys = np.stack(columns, axis=1)
    unique, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.ravel()
    order = np.argsort(inverse, kind="stable")
    bounds = np.searchsorted(inverse[order], np.arange(unique.shape[0] + 1))
    return unique, [row_block(order[bounds[i] : bounds[i + 1]]) for i in range(unique.shape[0])]


def check_class_keys(name: str, keys: np.ndarray, width: int) -> np.ndarray:
    """Validate restored class keys; raise CONFIG naming ``name`` if they are bad.

    Expected: shape (c, width), finite, every column but the last > 0, the last (h) >= 0.
    """
    keys = np.asarray(keys, dtype=float)
    if (
        keys.ndim != 2
        or keys.shape[1] != width
        or not np.isfinite(keys).all()
        or (keys[:, :-1] <= 0).any()
        or (keys[:, -1] < 0).any()
    ):
        raise ParscaleError(
            ErrorCode.CONFIG,
            f"expected finite class keys of shape (c, {width}) with dt, radius > 0 and h >= 0",
            name,
        )
    return keys


class RowsOf(Mapping):
    """The boundary arrays of some rows of a batch, each gathered on first use."""

    def __init__(self, bc: Boundary, rows: np.ndarray) -> None:
        self._bc, self._rows, self._taken = bc, rows, {}

    def __getitem__(self, name: str) -> np.ndarray:
        taken = self._taken.get(name)
        if taken is None:
            taken = self._taken[name] = self._bc[name][self._rows]
        return taken

    def __iter__(self) -> Iterator[str]:
        return iter(self._bc)

    def __len__(self) -> int:
        return len(self._bc)


def prefixed(name: str, counters: dict[str, int]) -> dict[str, int]:
    """A sub-integrator's counters under its name: ``{"name.key": value}``."""
    return {f"{name}.{k}": v for k, v in counters.items()}


class SubBatches:
    """A batch stepped in parts by other methods, merged into one result.

    The one mechanism of the composite methods (``auto``, the equilibrium skip,
    cvode's fallback): :meth:`run` steps some rows of the batch by a method, through
    views for a block of rows, else gathered and written back (state, step hints,
    ledger); the parts' ok masks, heat flows, further rates, methods, counters
    (under each method's name) and diagnostics (renumbered to the batch's rows) are
    merged. Rows no part takes keep their state and report no flow unless set.

    Parameters
    ----------
    n : int
        Rows of the batch.
    n_extra : int
        Columns of the further rates (0: none).
    own : str
        The composite's name: counters of its own reports (a nested part) are taken as
        they are, those of other methods under the method's name.

    """

    def __init__(self, n: int, n_extra: int = 0, own: str = "") -> None:
        self.own = own
        self.ok = np.ones(n, bool)
        self.q = np.zeros(n)
        self.extra = np.zeros((n, n_extra)) if n_extra else None
        self.methods: dict[str, int] = {}
        self.counters: dict[str, int] = {}
        self.messages: list[Diagnostic] = []

    def run(
        self,
        method: BatchIntegrator,
        rows: slice | np.ndarray,
        state: np.ndarray,
        radius: np.ndarray,
        bc: Boundary,
        dt: float,
        ctx: StepContext,
        prefix: str = "",
    ) -> StepReport:
        """``method.advance`` on ``rows`` of the batch, merged; returns its report.

        ``prefix`` goes before the text of the part's diagnostics.
        """
        view = isinstance(rows, slice)
        sub_state = state[rows]
        sub_ctx = ctx.take(rows)
        report = method.advance(
            sub_state,
            radius[rows],
            {k: v[rows] for k, v in bc.items()} if view else RowsOf(bc, rows),
            dt,
            sub_ctx,
        )
        if not view:
            state[rows] = sub_state
            ctx.put(rows, sub_ctx)
        self.add(rows, report, prefix)
        return report

    def add(self, rows: slice | np.ndarray, report: StepReport, prefix: str = "") -> None:
        """Take the ``report`` of the part ``rows`` (its diagnostics renumbered)."""
        self.ok[rows] = report.ok
        self.q[rows] = report.Q_mean
        if self.extra is not None:
            self.extra[rows] = report.extra
        for name, count in report.methods.items():
            self.methods[name] = self.methods.get(name, 0) + count
        self.counters.update(
            report.counters
            if report.method == self.own
            else prefixed(report.method, report.counters)
        )
        self.messages += [
            m.moved(rows).prefixed(prefix) if prefix else m.moved(rows) for m in report.messages
        ]

    def report(self, start: float, known: dict[str, np.ndarray] | None = None) -> StepReport:
        """The merged parts as one report of the composite (``start``: its perf_counter)."""
        return StepReport(
            self.own,
            self.ok,
            self.q,
            self.methods,
            self.counters,
            time.perf_counter() - start,
            self.messages,
            self.extra,
            known=known or {},
        )

    def result(
        self,
        state: np.ndarray,
        counters: dict[str, int] | None = None,
        known: dict[str, np.ndarray] | None = None,
    ) -> StepResult:
        """The merged, checked result (``state`` updated in place by the parts).

        ``counters`` go first, then the parts' (prefixed) ones.
        """
        return StepResult(
            state,
            self.q,
            self.ok,
            {**(counters or {}), **self.counters},
            self.messages,
            extra=self.extra,
            checked=True,
            known=known or {},
            methods=self.methods,
        )


def as_result(report: StepReport, state: np.ndarray) -> StepResult:
    """A composite's finished report (``state`` updated in place) as its ``_step``'s result.

    Its method, methods and counters stand as they are (the composite added the
    counters to its totals itself).
    """
    return StepResult(
        state,
        report.Q_mean,
        report.ok,
        report.counters,
        report.messages,
        extra=report.extra,
        checked=True,
        known=report.known,
        methods=report.methods,
        method=report.method,
        counted=True,
    )
