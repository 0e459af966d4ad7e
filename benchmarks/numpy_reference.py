"""A plain NumPy implementation of the closed loop, written independently of the package.

It is what a researcher would write from the equations: vectorised over robots, float64,
dense graph matrices, a hand-derived two-link regressor, hand-derived gradients and
Hessians of the circle/ellipse potential, and the closed-form collision force. It shares no
code with ``regionreach_jax`` so that it can serve as an oracle in the tests and as the
baseline in ``benchmarks/single_run.py``.

Supports any dimension ``n`` (the width of ``x0``), the ``two_link`` (planar),
``double_integrator`` and ``damped_point_mass`` robots, ``circle``/``ball``,
``ellipse``/``ellipsoid`` and ``halfspace`` constraints, ``sine`` references in the paper's
form or per axis, ``static`` ones, and both [C2] ``rho_mode`` readings.
"""

from __future__ import annotations

import numpy as np


class NumpyClosedLoop:
    """The closed loop of the README's model section for one resolved scenario dict."""

    def __init__(self, data: dict):
        rob, gains = data["robots"], data["gains"]
        self.n = n = len(rob["x0"])
        self.dim = len(rob["x0"][0])
        self.model = rob["model"]
        self.theta = np.broadcast_to(np.asarray(rob["theta"], float), (n, len(gains["Gamma"]))).copy()
        self.K = np.asarray(gains["K"], float)
        self.Gamma = np.asarray(gains["Gamma"], float)
        self.gamma, self.eta = gains["gamma"], gains["eta"]
        self.r, self.R = data["collision"]["r"], data["collision"]["R"]
        reg = data["region"]
        self.constraints = reg.get("constraints", [reg])
        self.l = np.asarray(gains["l"], float)
        ref = reg["reference"]
        self.ref = ref
        self.rho_mode = data["options"]["rho_mode"]
        self.A, self.pin = _dense_graph(data)

    # ---------------------------------------------------------------- region and reference
    def reference(self, t):
        ref, dim = self.ref, self.dim
        off = np.asarray(ref["offset"], float)
        if ref["kind"] == "static":
            return off, np.zeros(dim)

        def per_axis(key, axis):  # a number: the paper's form on one axis (speed 0, sine 1)
            value = ref[key]
            if isinstance(value, list):
                return np.asarray(value, float)
            if axis is None:
                return np.full(dim, float(value))
            return np.where(np.arange(dim) == min(axis, dim - 1), float(value), 0.0)

        s, a = per_axis("speed", 0), per_axis("amplitude", 1)
        om, ph = per_axis("omega", None), per_axis("phase", None)
        return off + s * t + a * np.sin(om * t + ph), s + a * om * np.cos(om * t + ph)

    def potential_grad_hess(self, x, z):
        """Gradient [N, n] and Hessian [N, n, n] of P(x_i; z_i), by hand."""
        dim = self.dim
        grad = np.zeros_like(x)
        hess = np.zeros(x.shape + (dim,))
        for l_k, c in zip(self.l, self.constraints):
            if c["shape"] == "halfspace":
                unit = np.asarray(c["normal"], float) / np.linalg.norm(c["normal"])
                f = (x - z) @ unit - c["offset"]
                df = np.broadcast_to(unit, x.shape)
                d2f = np.zeros(hess.shape)
            elif c["shape"] in ("circle", "ball"):
                d = x - z - np.asarray(c["offset"], float)
                f = np.sum(d**2, axis=1) - c["radius"] ** 2
                df = 2 * d
                d2f = np.broadcast_to(2 * np.eye(dim), hess.shape)
            else:
                d = x - z - np.asarray(c["offset"], float)
                axes = np.asarray(c["axes"], float)
                f = np.sum((d / axes) ** 2, axis=1) - 1
                df = 2 * d / axes**2
                d2f = np.broadcast_to(np.diag(2 / axes**2), hess.shape)
            active = f > 0
            fp = np.where(active, f, 0.0)
            grad += l_k * fp[:, None] * df
            hess += l_k * (active[:, None, None] * df[:, :, None] * df[:, None, :] + fp[:, None, None] * d2f)
        return grad, hess

    # ---------------------------------------------------------------- robot
    def dynamics(self, theta, x, v):
        """``M, C, D`` ``[N, n, n]`` and ``g`` ``[N, n]``."""
        n, dim = self.n, self.dim
        zero = np.zeros((n, dim, dim))
        if self.model == "double_integrator":
            return theta[:, 0, None, None] * np.eye(dim), zero, zero, np.zeros((n, dim))
        if self.model == "damped_point_mass":
            m, d = theta[:, 0], theta[:, 1]
            g = np.zeros((n, dim))
            g[:, -1] = 9.81 * m
            return m[:, None, None] * np.eye(dim), zero, d[:, None, None] * np.eye(dim), g
        a1, a2, a3, a4 = theta.T
        c, s = np.cos(x[:, 1]), np.sin(x[:, 1])
        M = np.empty((self.n, 2, 2))
        M[:, 0, 0] = a1 + 2 * a3 * c + 2 * a4 * s
        M[:, 0, 1] = M[:, 1, 0] = a2 + a3 * c + a4 * s
        M[:, 1, 1] = a2
        b = a3 * s - a4 * c
        C = np.zeros((self.n, 2, 2))
        C[:, 0, 0] = -b * v[:, 1]
        C[:, 0, 1] = -b * (v[:, 0] + v[:, 1])
        C[:, 1, 0] = b * v[:, 0]
        return M, C, zero, np.zeros((n, 2))

    def regressor(self, x, v, a, y):
        """Hand-derived Y(x, v, a, y) with M a + C y + D y + g = Y θ, [N, n, P]."""
        if self.model == "double_integrator":
            return a[:, :, None]
        if self.model == "damped_point_mass":  # θ = (m, d): m (a + g0 e_n) + d y
            lifted = a.copy()
            lifted[:, -1] += 9.81
            return np.stack([lifted, y], axis=-1)
        c, s = np.cos(x[:, 1]), np.sin(x[:, 1])
        q = -v[:, 1] * y[:, 0] - (v[:, 0] + v[:, 1]) * y[:, 1]  # row 1 of C y / b
        p = v[:, 0] * y[:, 0]  # row 2 of C y / b
        Y = np.zeros((self.n, 2, 4))
        Y[:, 0, 0] = a[:, 0]
        Y[:, 0, 1] = a[:, 1]
        Y[:, 1, 1] = a[:, 0] + a[:, 1]
        Y[:, 0, 2] = 2 * c * a[:, 0] + c * a[:, 1] + s * q
        Y[:, 1, 2] = c * a[:, 0] + s * p
        Y[:, 0, 3] = 2 * s * a[:, 0] + s * a[:, 1] - c * q
        Y[:, 1, 3] = s * a[:, 0] - c * p
        return Y

    # ---------------------------------------------------------------- closed loop
    def collision(self, x):
        diff = x[:, None, :] - x[None, :, :]
        d2 = np.sum(diff**2, axis=-1)
        r2, R2 = self.r**2, self.R**2
        active = (d2 > r2) & (d2 < R2)
        safe = np.where(active, d2, 2 * R2)
        coef = np.where(active, 4 * (R2 - r2) * (safe - R2) / (safe - r2) ** 3, 0.0)
        return np.sum(coef[:, :, None] * diff, axis=1)

    def rate(self, t, y):
        """Time derivative of the state dict ``y`` (x, v, theta_hat, z, w, alpha, beta, I)."""
        x, v, th, z, w, al, be, I = (y[k] for k in ("x", "v", "theta_hat", "z", "w", "alpha", "beta", "I"))
        x0, xd0 = self.reference(t)
        A, pin = self.A, self.pin
        L = np.diag(A.sum(axis=1)) - A
        e = L @ z + pin[:, None] * (z - x0)
        u = L @ w + pin[:, None] * (w - xd0)
        wdiff = np.linalg.norm(w[:, None, :] - w[None, :, :], axis=-1)
        I_dot = np.sum(A * wdiff, axis=1)
        if self.rho_mode == "with_region":
            I_dot = I_dot + pin * np.linalg.norm(w - xd0, axis=1)
        dom = self.collision(x)
        dxi, H = self.potential_grad_hess(x, z)
        dxi_rate = np.einsum("nij,nj->ni", H, v - w)
        nonzero = np.any(dom != 0, axis=1)
        w_dot = (
            -self.gamma * u
            - np.where(nonzero, np.exp(self.eta * np.where(nonzero, I, 0.0)), 0.0)[:, None] * dom
        )
        al_dot = -al * np.sum(e * (dom + dxi + v - w), axis=1)
        be_dot = -be * np.sum((dom + e) * dxi, axis=1)
        v_r = w - al[:, None] * e - be[:, None] * dxi
        a_r = w_dot - al[:, None] * u - al_dot[:, None] * e - be[:, None] * dxi_rate - be_dot[:, None] * dxi
        s = v - v_r
        Y = self.regressor(x, v, a_r, v_r)
        tau = np.einsum("nij,nj->ni", Y, th) - self.K * s - e - dxi - dom
        th_dot = -self.Gamma * np.einsum("nij,ni->nj", Y, s)
        M, C, D, g = self.dynamics(self.theta, x, v)
        v_dot = np.linalg.solve(M, (tau - np.einsum("nij,nj->ni", C + D, v) - g)[..., None])[..., 0]
        return {
            "x": v,
            "v": v_dot,
            "theta_hat": th_dot,
            "z": w,
            "w": w_dot,
            "alpha": al_dot,
            "beta": be_dot,
            "I": I_dot,
        }

    def initial_state(self, data: dict) -> dict:
        rob, est, gains = data["robots"], data["estimator"], data["gains"]
        n = self.n
        full = lambda v, k: np.broadcast_to(np.asarray(v, float), (n, k)).copy()  # noqa: E731
        return {
            "x": np.asarray(rob["x0"], float),
            "v": np.asarray(rob["v0"], float),
            "theta_hat": full(rob["theta_hat0"], len(gains["Gamma"])),
            "z": full(est["z0"], self.dim),
            "w": full(est["w0"], self.dim),
            "alpha": np.full(n, gains["alpha0"], float),
            "beta": np.full(n, gains["beta0"], float),
            "I": np.zeros(n),
        }

    def rk4_step(self, t, y, dt):
        k1 = self.rate(t, y)
        k2 = self.rate(t + dt / 2, {k: y[k] + dt / 2 * k1[k] for k in y})
        k3 = self.rate(t + dt / 2, {k: y[k] + dt / 2 * k2[k] for k in y})
        k4 = self.rate(t + dt, {k: y[k] + dt * k3[k] for k in y})
        return {k: y[k] + dt / 6 * (k1[k] + 2 * k2[k] + 2 * k3[k] + k4[k]) for k in y}

    def run(self, data: dict, num_steps: int, dt: float) -> list[dict]:
        """States at steps 0..num_steps (no event handling: keep horizons short)."""
        y = self.initial_state(data)
        states = [y]
        for k in range(num_steps):
            y = self.rk4_step(k * dt, y, dt)
            states.append(y)
        return states


def _dense_graph(data: dict):
    g = data["graph"]
    n = len(data["robots"]["x0"])
    A = np.zeros((n, n))
    if g["kind"] == "edges":
        for i, j, w in g["edges"]:
            A[int(i), int(j)] = A[int(j), int(i)] = w
    elif g["kind"] == "ring":
        for i in range(n):
            j = (i + 1) % n
            if i != j:
                A[i, j] = A[j, i] = g["weight"]
    elif g["kind"] == "path":
        for i in range(n - 1):
            A[i, i + 1] = A[i + 1, i] = g["weight"]
    elif g["kind"] == "complete":
        A[:] = g["weight"]
        np.fill_diagonal(A, 0.0)
    elif g["kind"] == "star":
        A[0, 1:] = A[1:, 0] = g["weight"]
    pin = np.zeros(n)
    pin[g["pinned"]] = g["pin_weight"]
    return A, pin
