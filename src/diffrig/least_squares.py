"""Levenberg–Marquardt for the package's least-squares solves (the refinement, `refine_solve`, and the
legs of the differentiable retargeting, `diff.retarget`): optimistix's trust region and termination
with a damped step from the normal equations, kept per accepted point (Levenberg 1944, Marquardt
1963; Nocedal & Wright, "Numerical Optimization", §10.3)."""

from __future__ import annotations

from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx


class _Normal(eqx.Module):
    jtj: jax.Array
    jtr: jax.Array


class NormalDampedNewton(optx.AbstractDescent):
    """Levenberg–Marquardt's damped step from the normal equations of the accepted point: JᵀJ and Jᵀr
    are formed once per accepted point and (JᵀJ + λI) δ = Jᵀr is solved by Cholesky for each trial
    step size, where optimistix's `DampedNewtonDescent` re-forms J and solves the stacked
    [J; √λ I] δ = [r; 0] by QR for every trial, the rejected ones included."""

    def init(self, y, f_info_struct):
        return _Normal(jnp.zeros((y.size, y.size), y.dtype), jnp.zeros(y.shape, y.dtype))

    def query(self, y, f_info, state):
        jac = f_info.jac.as_matrix()  # (residuals, unknowns), once per accepted point
        return _Normal(jac.T @ jac, (jac.T @ f_info.residual.ravel()).reshape(y.shape))

    def step(self, step_size, state):
        ok = step_size > jnp.finfo(step_size.dtype).eps  # as optimistix's damped step
        lam = jnp.where(ok, 1 / jnp.where(ok, step_size, 1), jnp.finfo(step_size.dtype).max)
        eye = jnp.eye(state.jtj.shape[0], dtype=state.jtj.dtype)
        factor = jax.scipy.linalg.cho_factor(state.jtj + lam * eye)
        delta = jax.scipy.linalg.cho_solve(factor, state.jtr.ravel())
        return -delta.reshape(state.jtr.shape), optx.RESULTS.successful


class LevenbergMarquardt(optx.AbstractGaussNewton):
    """optimistix's Levenberg–Marquardt (its trust region, damping λ = 1 / step size, Cauchy
    termination) with `NormalDampedNewton` as its descent: the same minima, in fewer
    factorisations. For unknowns y in one array (any shape) and a residual array."""

    rtol: float
    atol: float
    norm: Callable = optx.max_norm
    descent: optx.AbstractDescent = NormalDampedNewton()
    search: optx.AbstractSearch = optx.ClassicalTrustRegion()
    verbose: Callable = lambda **_: None
