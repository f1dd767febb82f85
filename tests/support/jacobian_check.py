"""The one central-difference check of the porous model's Jacobian (either grid)."""

import numpy as np


def full_jacobian(D, L, U):
    """Dense (n, M, V, M, V) Jacobian from the diagonal blocks and the couplings.

    ``L = None``: the spectral grid's structure (``U`` the per-variable couplings
    (n, V, M, M)), assembled independently of the integrators' ``dense_matrix``.
    """
    n, m, v, _ = D.shape
    if L is None:
        J = np.zeros((n, m, v, m, v))
        for i in range(m):
            J[:, i, :, i, :] = D[:, i]
            for j in range(m):
                for w in range(v):
                    J[:, i, w, j, w] += U[:, w, i, j]
        return J
    J = np.zeros((n, m, v, m, v))
    for i in range(m):
        J[:, i, :, i, :] = D[:, i]
        if i:
            J[:, i, np.arange(v), i - 1, np.arange(v)] = L[:, i]
        if i < m - 1:
            J[:, i, np.arange(v), i + 1, np.arange(v)] = U[:, i]
    return J


def assert_jacobian_matches(model, Y, batch, rel_step=1e-5, capped=None):
    """Central differences of ``model.rhs`` and its quadratures against ``model.jacobian``.

    ``Y`` (n, M, V); steps ``rel_step |Y|`` (central differences: error ~ rel_step^2);
    ``capped`` maps (node, variable) to the largest step of particle 0 there (to stay
    inside a ramp). Agreement to 1e-6 of the entries' scale plus the round-off of the
    differences.
    """
    D, L, U, G = model.jacobian(Y, batch)
    G = G.dense() if hasattr(G, "dense") else G
    J = full_jacobian(D, L, U)
    m, v = Y.shape[1:]
    for i in range(m):
        for w in range(v):
            h = rel_step * np.abs(Y[:, i, w])
            if capped and (i, w) in capped:
                h[0] = min(h[0], capped[(i, w)])
            Yp, Ym = Y.copy(), Y.copy()
            Yp[:, i, w] += h
            Ym[:, i, w] -= h
            (fp, qp), (fm, qm) = model.rhs(Yp, batch), model.rhs(Ym, batch)
            fd = (fp - fm) / (2 * h[:, None, None])
            scale = np.abs(J[:, :, :, i, w]).max() + np.abs(fd).max()
            roundoff = 1e-14 * np.abs(fp).max() / h.min()  # big conduction terms
            assert np.abs(fd - J[:, :, :, i, w]).max() <= 1e-6 * scale + roundoff, (i, w)
            gd = (qp - qm) / (2 * h[:, None])
            gscale = np.abs(G[:, i, w]).max(axis=0) + np.abs(gd).max(axis=0)
            g_roundoff = 1e-14 * np.abs(qp).max(axis=0) / h.min()
            assert (np.abs(gd - G[:, i, w]).max(axis=0) <= 1e-6 * gscale + g_roundoff).all(), (i, w)
