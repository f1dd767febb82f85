"""What a :class:`~parscale.server.system.ParticleSystem` hands out: step results, snapshots."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from parscale.server.integrators import StepReport


@dataclass
class AdvanceResult:
    """Outcome of :meth:`ParticleSystem.advance` for the ids given, in their order.

    Attributes
    ----------
    ids : ndarray of int64, shape (k,)
    ok : ndarray of bool, shape (k,)
        False where the integrator failed; those particles kept their start state and time.
    outputs : dict of str to ndarray
        Requested outputs (see :data:`parscale.protocol.fields.OUTPUT_FIELDS`).
    report : StepReport
        Integrator report (method, counters, wall time).
    failed_ids : ndarray of int64
        The ids not ok.
    deferred : bool
        The new state is not computed yet: :meth:`ParticleSystem.finish_step` (which
        every other method of the system runs first) computes it.

    """

    ids: np.ndarray
    ok: np.ndarray
    outputs: dict[str, np.ndarray]
    report: StepReport
    failed_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    deferred: bool = False


@dataclass
class SystemState:
    """Everything needed to continue a :class:`ParticleSystem` bit for bit (arrays in row order).

    Attributes
    ----------
    ids : ndarray of int64, shape (n,)
    radius : ndarray, shape (n,)
        m.
    time : ndarray, shape (n,)
        Each particle's own time, s.
    T : ndarray, shape (n, M)
        Node temperatures, K, centre first.
    Q_surface : ndarray, shape (n,)
        Mean heat flow into each particle over its last step, W.
    boundary : dict of str to ndarray, shape (n,)
        Held boundary values, one entry per boundary field of the scene.
    integrator : str
        Integrator name in use.
    integrator_state : dict of str to ndarray
        What the integrator remembers between steps and bases its choices on:
        ``exact_cache`` (c, 3) = (dt s, radius m, h W/(m^2 K)) of the cached propagator
        classes, least recently used first; ``auto_last_keys`` (k, 2) = (radius, h) of
        the classes ``auto`` saw in its last step. Missing when the integrator has none.
    counters : dict
        ``steps``, ``particle_steps``, ``methods`` (dict) and ``integrator_totals`` (dict).
    extras : dict of str to ndarray
        ``E_resize`` (n,) J; scenes with species add ``C`` (n, M, K) concentrations in
        kmol/m^3, ``Q_reaction`` (n,) W and ``N_surface`` (n, G) kmol/s over the last
        step, ``N_resize`` (n, K) kmol, and ``step_hint`` (n,) s, the integrator's next
        internal step per particle. Per-gas-species boundary fields have shape (n, G).
    modal : dict of str to ndarray
        Particles moved between shards only (:func:`parscale.server.shards.take_particles`):
        their modal state, ``z`` (n, M), ``key`` (n, 2) and ``inside`` (n,) of
        :meth:`~parscale.server.store.ParticleStore.take_modal`, so that they step on bit
        for bit. Empty in checkpoints (they hold node temperatures: a restored particle
        is projected again at its first exact step, as the saved system's particles are
        after the checkpoint) and where no particle is in a modal state.

    """

    ids: np.ndarray
    radius: np.ndarray
    time: np.ndarray
    T: np.ndarray
    Q_surface: np.ndarray
    boundary: dict[str, np.ndarray]
    integrator: str
    integrator_state: dict[str, np.ndarray] = field(default_factory=dict)
    counters: dict[str, Any] = field(default_factory=dict)
    extras: dict[str, np.ndarray] = field(default_factory=dict)
    modal: dict[str, np.ndarray] = field(default_factory=dict)
