"""``auto`` in scenes with species: particles in equilibrium are skipped, the rest resolved.

With ``solver.accuracy_concentration`` (kmol/m^3; and ``solver.accuracy`` in K when the
scene has a heat equation) a particle is *skipped* for a step (its state held, its time
advanced, its surface flows and reaction heat reported as they are at the held state)
when holding it cannot leave more than the room in its ledger. Three checks, in units of
the targets (weights ``w = 1 / accuracy`` on each potential: T in K, gas per m^3 of pore
gas, solids and liquids per m^3 of particle):

* **drift**: one right-hand side at the held state with the step's data; its largest
  weighted rate ``d`` (1/s). Holding the state for ``dt`` leaves out ``d dt`` of the
  targets as long as the rates stay what they are.
* **growth**: they stay so, to ``e^0.1``, while the weighted logarithmic norm of the
  Jacobian, ``mu = max_i (J_ii + sum_{j != i} |J_ij| w_i / w_j)`` (an upper bound on how
  fast any perturbation grows in the weighted max norm), times the particle's time
  skipped in a row stays at most :data:`GROWTH_MAX`; and a particle whose ``mu`` exceeds
  :data:`MAX_SKIP_GROWTH` is not skipped at all: its dynamics could amplify what skipping
  leaves (a reaction that can run away, such as an exothermic one with reactant left,
  even while its rates are still small). Conduction and diffusion add nothing to ``mu``
  (their rows sum to 0 or less). Any positive weights give a valid bound, so a variable
  that drives others without being driven back (the solid of a burnt-out particle, which
  only decays) is weighted up (:func:`one_way_boosts`) where that lowers the bound; the
  drift ``d`` and the ledger then use the same weights. The bound of a held state is kept
  (see :meth:`PorousAuto._plan`); a new one starts a new run.
* **ledger**: ``accuracy_used`` (per particle, a fraction of the targets) adds
  :data:`DRIFT_MARGIN` ``d dt`` for every skipped step and is never refunded; a step is
  skipped only if it stays at most 1. ``skipped_time`` (s) is the time skipped in a row;
  a resolved step resets it.

So ``accuracy_used`` times the targets bounds the sum of what each run of skipped steps
left in the particle when the run ended (``stats`` reports it): a local error, like an
integrator's tolerance, which the particle's dynamics then carry on as they carry any
perturbation (the growth cap keeps skipping to particles whose dynamics amplify it by at
most ``e^(MAX_SKIP_GROWTH t)``). A particle in equilibrium (flat at the gas temperature
and composition, its reactions at rest) has ``d`` near 0 and is skipped until its data
change: a new ``T_fluid`` gives a large ``d`` at once. Data that keep changing by a little
(a DEM's gas temperature) fill the ledger by a little each step; once it is full the
particle is resolved from then on. The energy and mole balances of a skipped particle hold
to within what its ledger says (it reports the held state's flows). The other particles
are stepped by ``rosenbrock`` as one sub-batch.

On the spectral grid the transport matrix has off-diagonal entries of both signs, so the
max-norm bound above would count the diffusion as growth (orders of magnitude above
:data:`MAX_SKIP_GROWTH`). There the growth bound is the logarithmic norm in the
volume-weighted 2-norm with the same weights (:func:`volume_weighted_growth`), in which
the Galerkin transport is dissipative, and the drift ``d`` (and so the ledger) is taken
``kappa`` times larger (:func:`norm_equivalence`: the constant between that norm and the
weighted max norm, a grid constant of tens), so that the max-norm statement above still
holds, more conservatively.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from parscale.server.integrators.base import BatchIntegrator, StepContext, StepResult
from parscale.server.integrators.common import SubBatches
from parscale.server.integrators.dense import dense_matrix
from parscale.server.integrators.rosenbrock import RosenbrockIntegrator
from parscale.server.models.state import StateArray, sized
from parscale.server.validation import row_block

#: The skipped time in a row times the growth bound stays below this.
GROWTH_MAX = 0.1
#: What a skipped step adds to the ledger, per unit of ``d dt``: e^0.1, the most the
#: run's later steps can amplify what this one left.
DRIFT_MARGIN = float(np.exp(GROWTH_MAX))
#: Particles whose growth bound exceeds this (1/s) are never skipped.
MAX_SKIP_GROWTH = 1.0
#: What the ledger stores for a growth bound that is not finite (a finite checkpoint).
NO_BOUND = 1e300
#: The largest factor :func:`one_way_boosts` puts on a variable's weight.
MAX_BOOST = 1e8
#: The per-particle ledger (``skip_boost`` has one value per variable of a node).
SKIP_LEDGER = {
    "accuracy_used": StateArray(
        (), 0.0, "1", "fraction of the accuracy targets skipping has used (never refunded)"
    ),
    "skipped_time": StateArray((), 0.0, "s", "time skipped in a row"),
    "skip_growth": StateArray((), -1.0, "1/s", "growth bound of the held state (-1: none)"),
    "skip_signature": StateArray((), 0.0, "1", "signature of the state the growth bound holds for"),
    "skip_radius": StateArray((), 0.0, "m", "radius the growth bound holds for"),
    "skip_boost": StateArray(
        ("V",),
        1.0,
        "1",
        "factors on the variables' weights the "
        "growth bound was computed with, one per variable of a node",
    ),
}
SKIP_LEDGER = {
    k: replace(v, scenes="`auto` in a scene with species and `solver.accuracy_concentration`")
    for k, v in SKIP_LEDGER.items()
}


def cross_sums(size: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``sum_{u != v} size_vu w_v / w_u`` per row (n, M, V) of blocks ``size`` (n, M, V, V).

    One product per column (numpy's reductions over an axis of 2-4 are slow).
    """
    idx = np.arange(size.shape[-1])
    inv = 1.0 / w
    out = size[..., :, 0] * inv[..., 0, None]
    for u in range(1, size.shape[-1]):
        out += size[..., :, u] * inv[..., u, None]
    out *= w
    out -= size[..., idx, idx]
    return out


def own_rows(diag: np.ndarray, lower: np.ndarray, upper: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Each row's own diagonal entry plus its neighbour couplings, weighted, (n, M, V).

    ``lower`` and ``upper`` (n, M, V) couple a node to its inner and outer neighbour (same
    variable; entries 0 and M - 1 unused): ``|J_i,i-1| w_i / w_i-1`` and the like. A
    factor on all nodes of a variable leaves them as they are.
    """
    idx = np.arange(diag.shape[-1])
    row = diag[..., idx, idx].copy()
    row[:, 1:] += np.abs(lower[:, 1:]) * (w[:, 1:] / w[:, :-1])
    row[:, :-1] += np.abs(upper[:, :-1]) * (w[:, :-1] / w[:, 1:])
    return row


def own_rows_dense(diag: np.ndarray, coupling: np.ndarray, w: np.ndarray) -> np.ndarray:
    """:func:`own_rows` for the spectral grid's Jacobian, (n, M, V).

    ``coupling`` (n, V, M, M) couples each variable to itself at every other node (0 on
    the diagonal): ``J_vv,ii + sum_{j != i} |J_vv,ij| w_i / w_j``. Unlike the finite
    volumes' conduction, a high-order transport matrix has off-diagonal entries of both
    signs, so its rows can add to the bound (the bound stays valid, only less tight).
    """
    idx = np.arange(diag.shape[-1])
    wt = w.transpose(0, 2, 1)  # (n, V, M)
    off = np.matmul(np.abs(coupling), (1.0 / wt)[..., None])[..., 0] * wt  # (n, V, M)
    return diag[..., idx, idx] + off.transpose(0, 2, 1)


def volume_weighted_growth(
    diag: np.ndarray, coupling: np.ndarray, w: np.ndarray, volume: np.ndarray
) -> np.ndarray:
    """Logarithmic norm (1/s, (n,)) of the spectral grid's Jacobian in a weighted 2-norm.

    The norm is ``||x||^2 = sum_i V_i sum_v (w_iv x_iv)^2`` (``volume`` (M,) the node
    volumes, ``w`` (n, M, V) > 0): the largest eigenvalue of the symmetric part of
    ``S J S^-1``, ``S = diag(sqrt(V_i) w_iv)``. The Galerkin transport is symmetric and
    dissipative in the node-volume inner product, so with weights constant over the nodes
    it adds nothing, as the finite volumes' transport adds nothing to the max-norm bound;
    the local blocks add the largest eigenvalue of their weighted symmetric part.
    """
    n = diag.shape[0]
    S = (np.sqrt(volume)[None, :, None] * w).reshape(n, -1)
    A = dense_matrix(diag, coupling)
    A *= S[:, :, None]
    A /= S[:, None, :]
    A += A.transpose(0, 2, 1)
    A *= 0.5
    return np.linalg.eigvalsh(A)[:, -1]


def norm_equivalence(volume: np.ndarray, n_vars: int) -> float:
    """``kappa = sqrt(n_vars sum V / min V)``, from the node volumes ``volume`` (M,).

    With ``||x||_inf <= ||x||_V / sqrt(min V)`` and ``||x||_V <= sqrt(n_vars sum V)
    ||x||_inf``, the product of the two constants between the weighted max norm of the drift and the
    volume-weighted 2-norm of :func:`volume_weighted_growth` (same weights): a perturbation
    that grows at most like ``e^(mu t)`` in the one grows at most like ``kappa e^(mu t)``
    in the other.
    """
    return float(np.sqrt(n_vars * volume.sum() / volume.min()))


def weighted_growth(
    diag: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    w: np.ndarray,
    size: np.ndarray | None = None,
) -> np.ndarray:
    """Weighted logarithmic norm (max norm) of a block-tridiagonal Jacobian, 1/s, (n,).

    ``diag`` (n, M, V, V) are the diagonal blocks (row, column), ``lower`` and ``upper``
    as for :func:`own_rows`, ``w`` (n, M, V) > 0 the weights of the variables; ``size``,
    if given, is ``abs(diag)``.
    """
    size = np.abs(diag) if size is None else size
    return (own_rows(diag, lower, upper, w) + cross_sums(size, w)).max(axis=(1, 2))


def boosts(own: np.ndarray, cross: np.ndarray, a: np.ndarray) -> np.ndarray:
    """:func:`one_way_boosts` from the rows' own parts and cross sums (n, M, V) each."""
    with np.errstate(divide="ignore", invalid="ignore"):  # x / 0: no limit there
        room = np.where(own < 0.0, -own / cross, 1.0).min(axis=1)
        d = a.max(axis=1, keepdims=True)
        cap = np.where(a > 0.0, d / a, MAX_BOOST)
    return np.clip(np.fmin(room, cap), 1.0, MAX_BOOST)


def one_way_boosts(
    diag: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    w: np.ndarray,
    a: np.ndarray,
    size: np.ndarray | None = None,
) -> np.ndarray:
    """Per-variable factors (n, V) >= 1 on the weights that tighten :func:`weighted_growth`.

    Any positive weights give a valid bound; the target weights ``w`` (n, M, V) give a
    loose one where a variable drives others but is not driven back: the solid of a
    burnt-out particle (rate constant k) adds ``k`` to the gas and heat rows although it
    only decays. Weighting such a variable ``beta`` times more divides its column's terms
    by ``beta`` and multiplies its own row's cross terms by it, so ``beta`` goes up to
    where that row, with its neighbour couplings (:func:`own_rows`), still sums to at
    most 0 (what is left of ``-J_vv`` after the neighbours, over its cross terms, the
    least over the nodes; 1 where nothing is left), to :data:`MAX_BOOST`, and to where its
    weighted drift ``a`` (n, V), 1/s, reaches the particle's largest: the drift is not
    raised. ``size``, if given, is ``abs(diag)``.
    """
    size = np.abs(diag) if size is None else size
    return boosts(own_rows(diag, lower, upper, w), cross_sums(size, w), a)


class PorousAuto(BatchIntegrator):
    """``auto`` with accuracy targets in scenes with species: skips what is in equilibrium.

    See the module docstring; rosenbrock steps the rest.
    """

    name = "auto"
    models = frozenset({"porous"})

    def __init__(self, model, solver) -> None:
        super().__init__(model, solver)
        if solver.accuracy_concentration is None or (model.heat and solver.accuracy is None):
            raise ValueError(
                "skipping needs solver.accuracy_concentration (and accuracy with a heat equation)"
            )
        self.resolved = RosenbrockIntegrator(model, solver)
        accuracy = np.full(model.n_vars, float(solver.accuracy_concentration))
        if model.heat:
            accuracy[0] = float(solver.accuracy)
        self.accuracy = accuracy  # per variable: K, then kmol/m^3
        #: the signature's weights: a fixed pseudo-random vector over a particle's state
        probe = np.random.default_rng(20261221).uniform(
            0.5, 1.5, model.n_nodes * (model.n_vars + 1)
        )
        self._probe = probe[: model.n_nodes * model.n_vars]
        self._probe_T = probe[model.n_nodes * model.n_vars :]  # held T of isothermal scenes
        #: the spectral grid: growth in the volume-weighted 2-norm, the drift times kappa
        self.dense = getattr(model.grid, "scheme", "fv") == "spectral"
        self.norm_factor = norm_equivalence(model.grid.volume, model.n_vars) if self.dense else 1.0

    def ledger_arrays(self) -> dict[str, StateArray]:
        """:data:`SKIP_LEDGER`, ``skip_boost`` with this model's variables per node."""
        return sized(SKIP_LEDGER, {"V": self.model.n_vars})

    def _step(
        self, T: np.ndarray, radius: np.ndarray, bc, dt: float, ctx: StepContext
    ) -> StepResult:
        """Advance ``T`` (the flattened reactive state, (n, M V)); the ledger in place.

        ``ctx.ledger``: the arrays of :data:`SKIP_LEDGER` ((n,), ``skip_boost`` (n, V));
        without them every particle starts a fresh ledger.
        """
        n = T.shape[0]
        ledger = ctx.ledger
        for name, spec in self.ledger_arrays().items():
            if ledger.get(name) is None:
                ledger[name] = np.full((n, *spec.shape), spec.initial)
        used, skipped = ledger["accuracy_used"], ledger["skipped_time"]
        skip, rates, held, counters = self._plan(T, radius, bc, dt, ctx.T_fixed, ledger)
        resolve = np.flatnonzero(~skip)
        parts = SubBatches(n, held.shape[1] - 1, own=self.name)
        parts.q[:], parts.extra[:] = held[:, 0], held[:, 1:]  # skipped: the rates they hold
        if resolve.size < n:
            parts.methods["skipped"] = n - resolve.size
        if resolve.size:
            parts.run(self.resolved, row_block(resolve), T, radius, bc, dt, ctx)
        skipped[~skip] = 0.0
        used[skip] += DRIFT_MARGIN * rates[skip] * dt
        skipped[skip] += dt
        return parts.result(T, counters)

    def _plan(self, T, radius, bc, dt, T_fixed, ledger):
        """Which particles to skip; the weighted drift rates d (1/s); the rest, the counters.

        The rest: the quadrature rates at the held state (n, n_quad: surface heat flow W,
        reaction heat W, gas inflows kmol/s). The growth bound of a held state is kept in
        the ledger with the state's signature (a fixed weighted sum of its values) and
        its radius, and reused while both are the same: it is computed without
        the surface's film and radiation terms, which only add negative amounts to the
        diagonal, so it holds whatever ``h`` and ``k_mass`` the later steps bring.
        """
        model = self.model
        n = T.shape[0]
        used, skipped = ledger["accuracy_used"], ledger["skipped_time"]
        Y = T.reshape(n, model.n_nodes, model.n_vars)
        batch = model.prepare(radius, bc, model.start_temperature(T, T_fixed))
        with np.errstate(all="ignore"):
            f, quad = model.rhs(Y, batch)
            scale = model.potential_scale(Y, batch)
            w = (np.ones_like(Y) if scale is None else np.abs(scale)) / self.accuracy
            a = np.abs(f * w).max(axis=1)  # per variable, (n, V)
            d = self.norm_factor * a.max(axis=1)
            candidate = used + DRIFT_MARGIN * d * dt <= 1.0
        skip = np.zeros(n, bool)
        rows = np.flatnonzero(candidate)
        fresh = rows[:0]
        if rows.size:
            with np.errstate(all="ignore"):
                signature = self._signature(T, w, radius, T_fixed, rows)
            stale = ~(
                (ledger["skip_signature"][rows] == signature)
                & (ledger["skip_radius"][rows] == radius[rows])
                & (ledger["skip_growth"][rows] >= 0.0)
            )
            fresh = rows[stale]
            if fresh.size:
                self._growth(Y, batch, w, a, fresh, ledger)
                ledger["skip_signature"][fresh] = signature[stale]
                ledger["skip_radius"][fresh] = radius[fresh]
                skipped[fresh] = 0.0  # a new bound: a new run
            mu, beta = ledger["skip_growth"][rows], ledger["skip_boost"][rows]
            with np.errstate(all="ignore"):
                d[rows] = self.norm_factor * (a[rows] * beta).max(axis=1)  # in those weights
                skip[rows] = (
                    (mu <= MAX_SKIP_GROWTH)
                    & (mu * (skipped[rows] + dt) <= GROWTH_MAX)
                    & (used[rows] + DRIFT_MARGIN * d[rows] * dt <= 1.0)
                )
        return (
            skip,
            d,
            quad,
            {
                "skipped": int(skip.sum()),
                "candidates": int(rows.size),
                "growth_bounds": int(fresh.size),
            },
        )

    def _signature(self, T, w, radius, T_fixed, rows) -> np.ndarray:
        """What the growth bound of ``rows`` depends on, in one number each (n_rows,).

        A fixed pseudo-random weighted sum of the state in units of the targets (``w``,
        (n, M, V)), so that a change of a thousandth of a target at one node moves it far
        above its round-off, and, in an isothermal scene, of the held temperatures (its
        reactions follow them). (The radius is kept as it is, ``skip_radius``.)
        """
        scaled = T[rows] * w[rows].reshape(rows.size, -1)
        signature = scaled @ self._probe
        if T_fixed is not None:
            signature += T_fixed[rows] @ self._probe_T
        return signature

    def _growth(self, Y, batch, w, a, rows, ledger) -> None:
        """The growth bound (>= 0) and the weights' factors of ``rows``, into the ledger."""
        whole = rows.size == Y.shape[0]
        sub = batch if whole else batch.take(rows)
        inner = replace(sub, surface_coeff=np.zeros_like(sub.surface_coeff), radiation=None)
        w, a = (w, a) if whole else (w[rows], a[rows])
        if self.dense:
            mu, beta = self._dense_growth(Y if whole else Y[rows], inner, w, a)
            ledger["skip_growth"][rows] = np.where(np.isfinite(mu), np.maximum(mu, 0.0), NO_BOUND)
            ledger["skip_boost"][rows] = beta
            return
        diag, lower, upper, _ = self.model.jacobian(Y if whole else Y[rows], inner)
        with np.errstate(all="ignore"):
            size = np.abs(diag)
            own = (  # the same under the boosts
                own_rows(diag, lower, upper, w)
                if lower is not None
                else own_rows_dense(diag, upper, w)
            )
            cross = cross_sums(size, w)
            plain = (own + cross).max(axis=(1, 2))
            beta = boosts(own, cross, a)
            mu = (own + cross_sums(size, w * beta[:, None, :])).max(axis=(1, 2))
            worse = ~(mu <= plain)  # the boosts did not help: none
            beta[worse] = 1.0
            mu = np.where(worse, plain, mu)
        ledger["skip_growth"][rows] = np.where(np.isfinite(mu), np.maximum(mu, 0.0), NO_BOUND)
        ledger["skip_boost"][rows] = beta

    def _dense_growth(self, Y, batch, w, a) -> tuple[np.ndarray, np.ndarray]:
        """The spectral grid's growth bound (n,) and weight factors (n, V).

        :func:`volume_weighted_growth` of the whole Jacobian, with the factors of
        :func:`boosts` from the node blocks without the transport (which the norm keeps
        dissipative), kept only where they lower the bound.
        """
        diag, _, coupling, _, own = self.model.jacobian(Y, batch, transport_diagonal=True)
        volume = self.model.grid.volume
        idx = np.arange(diag.shape[-1])
        with np.errstate(all="ignore"):
            local = diag.copy()
            local[..., idx, idx] -= own
            size = np.abs(local)
            beta = boosts(local[..., idx, idx], cross_sums(size, w), a)
            finite = np.isfinite(diag).all(axis=(1, 2, 3)) & np.isfinite(coupling).all(
                axis=(1, 2, 3)
            )
            mu = np.full(diag.shape[0], np.inf)
            beta[~finite] = 1.0
            if finite.any():
                d, c, wf, bf = diag[finite], coupling[finite], w[finite], beta[finite]
                plain = volume_weighted_growth(d, c, wf, volume)
                boosted = volume_weighted_growth(d, c, wf * bf[:, None, :], volume)
                worse = ~(boosted <= plain)
                bf[worse] = 1.0
                beta[finite] = bf
                mu[finite] = np.where(worse, plain, boosted)
        return mu, beta

    def accuracy_stats(self, ledger: dict[str, np.ndarray]) -> dict:
        """``stats``'s ``accuracy``: the targets and the bounds skipping has used."""
        used = ledger["accuracy_used"]
        out = {
            "target_concentration": float(self.accuracy[-1]),
            "used_max": float(used.max()) if used.size else 0.0,
            "used_mean": float(used.mean()) if used.size else 0.0,
            "skipping": int(np.count_nonzero(ledger["skipped_time"] > 0.0)),
        }
        if self.model.heat:
            out["target"] = float(self.accuracy[0])
        return out

    def export_memory(self) -> dict[str, np.ndarray]:
        """Nothing: the ledger is the store's, saved with the state."""
        return {}
