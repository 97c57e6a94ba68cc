"""Relief sites: small loads that bring a jaw-only equilibrium back inside the tet barriers.

A jaw target's force fit starts from the flesh with its mandible posed and no load (the
optimizer's jaw start). Where the slit between the lips ends, at the mouth corners, that
state is a crack tip: opening the jaw far (ICT's jawOpen, 18 degrees) stretches the few
tets at the tip past the torn limit while the flesh a tet away is fine. Such a start is
not admissible, and scaling the fit's forces down only approaches it.

``relieve`` finds, instead, point loads at the control candidates among the offending
tets' corners that pull them back: Gauss-Newton on the violated measures (largest
principal stretch, isochoric stretch, volume ratio of each tet past its goal), each step
the minimum-norm load whose linear response (the tangent at the current equilibrium) puts
them at their goals, shortened until the equilibrium of the new load is less far past
them. The goals lie ``MARGIN`` of the way back from each barrier's limit towards where it
starts to act; a tet whose held corners alone keep it past a goal (but inside the limit)
stays there. The sites become control sites of the target, their loads part of its start
(fenics_face.optimize.optimizer): held sites are then held where those loads put them,
point forces start at them; kernel forces (a centimetre wide) cannot act on a crack tip's
few tets, so a force-controlled kernel fit gets no relief and the target is refused.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import SolverError
from ..fem import portable_math
from ..fem.tet_geometry import (
    deformation_gradients,
    isochoric_stretch,
    largest_stretches,
    stretch_invariant,
    volume_ratios,
)
from .control_loads import ControlLoads

#: how far back from each barrier's limit the relieved state's measures are put: a fraction
#: of the band where the barrier acts (stretch 3 limit, 2 active: goal 2.75)
MARGIN = 0.25
#: a measure this close to its goal has reached it (the steps put it there exactly, to round-off)
GOAL_TOLERANCE = 1e-6
#: Gauss-Newton rounds before giving up, and the halvings of a round's step
MAX_ROUNDS = 12
MAX_HALVINGS = 5


@dataclass
class Relief:
    """A relieved jaw-only state: its equilibrium, the relief sites (input nodes) and their
    point loads, scaled like the fit's (``forces``: point_loads(problem).loads(sites,
    force_scale * z))."""

    result: object                 # NewtonResult
    sites: np.ndarray
    z: np.ndarray                  # 3 per site

    @property
    def u(self) -> np.ndarray:
        """The relieved equilibrium's displacement (dof array, m)."""
        return self.result.u

    def forces(self, problem) -> np.ndarray:
        """The relief loads as a dof array (N)."""
        if len(self.sites) == 0:
            return np.zeros(problem.model.num_dofs)
        return point_loads(problem).loads(self.sites, problem.force_scale * self.z.reshape(-1, 3))


def point_loads(problem) -> ControlLoads:
    """Point loads on the problem's model (a site's force on its node alone): a relief acts
    on the few tets at a crack tip, which a kernel load spread over a centimetre cannot."""
    return ControlLoads(problem.model, problem.solver.constrained_dofs)


def goals(barrier) -> tuple[float, float, float]:
    """(largest stretch, isochoric stretch I1_bar, volume ratio J) a relieved tet must keep:
    ``MARGIN`` of each barrier's band back from its limit."""
    s = barrier.stretch_limit - MARGIN * (barrier.stretch_limit - barrier.stretch_active)
    j = barrier.j_floor + MARGIN * (barrier.j_active - barrier.j_floor)
    return s, stretch_invariant(s), j


def offending(barrier, u: np.ndarray, limits: bool = False) -> list[tuple[int, str, float]]:
    """The (tet, measure, goal - value) of every tet past a goal in state u (dof array, m);
    measure "s" (largest stretch, too large), "i" (I1_bar, too large) or "j" (J, too small).
    ``limits``: past the limits themselves instead (the barriers' floor and limit, the
    largest stretch past the stretch limit: a torn tet)."""
    m = barrier.model
    nodal = m.to_nodal(u)
    J = volume_ratios(m.points, m.tets, nodal)
    inv = isochoric_stretch(m.points, m.tets, nodal)       # inf where J <= 0: the J rows see those
    largest = largest_stretches(m.points, m.tets, nodal)
    s_goal, i_goal, j_goal = (barrier.stretch_limit, barrier.i_limit, barrier.j_floor) if limits else goals(barrier)
    tol = 0.0 if limits else GOAL_TOLERANCE
    out = [(int(k), "s", s_goal - largest[k]) for k in np.flatnonzero(largest > s_goal + tol)]
    out += [(int(k), "i", i_goal - inv[k]) for k in np.flatnonzero((J > 0) & (inv > i_goal + tol))]
    out += [(int(k), "j", j_goal - J[k]) for k in np.flatnonzero(J < j_goal - tol)]
    return out


def measure_gradient(F: np.ndarray, rest_inverse: np.ndarray, measure: str) -> np.ndarray:
    """d measure / d (corner positions) of one tet, shape (4, 3): F its deformation gradient,
    rest_inverse the inverse of its rest edge matrix (columns X_i - X_0)."""
    J = np.linalg.det(F)
    if measure == "s":
        U, _, Vt = np.linalg.svd(F)
        dF = np.outer(U[:, 0], Vt[0])
    elif measure == "i":
        c = float(portable_math.cbrt(J)) ** 2
        dF = (2.0 * F - (2.0 / 3.0) * np.sum(F * F) * np.linalg.inv(F).T) / c
    else:
        dF = J * np.linalg.inv(F).T
    H = dF @ rest_inverse.T          # column a - 1: the gradient at corner a = 1, 2, 3
    return np.vstack([-H.sum(axis=1), H.T])


def relieve(problem, target, result, candidates: np.ndarray, start: Relief | None = None) -> Relief | None:
    """The relief of the jaw-only equilibrium ``result`` of ``target`` (module docstring):
    every tet with a candidate corner inside the goals. None when a tet past a limit has no
    candidate corner (held nodes only: no load can move it), or no load at the candidates
    brings the state inside the goals in MAX_ROUNDS rounds. ``start``: the relief of another
    target's jaw pose, whose sites and loads are taken, with no round of its own, when their
    equilibrium is less far past the goals than ``result`` (a target with the same pose).
    Collective over the model's ranks."""
    p, barrier = problem, problem.barrier
    m = p.model
    u = result.u
    movable = np.isin(m.tets, candidates).any(axis=1)     # a tet with a candidate corner
    if any(not movable[k] for k, _, _ in offending(barrier, u, limits=True)):
        return None                                        # torn or crushed between held nodes

    def relievable(state):
        return [b for b in offending(barrier, state) if movable[b[0]]]

    loads = point_loads(p)
    sites = np.zeros(0, dtype=np.int64)
    z = np.zeros(0)
    if start is not None and len(start.sites):
        target.u = start.u             # Newton from the other pose's relieved state
        try:
            trial = p.solve_target(target, loads.loads(start.sites, p.force_scale * start.z.reshape(-1, 3)),
                                   robust=True, base=u)
        except SolverError:
            trial = None
        if trial is not None and violation(relievable(trial.u)) < violation(relievable(u)):
            sites, z, result, u = start.sites.copy(), start.z.copy(), trial, trial.u
    # the other pose's relief ended where its rounds got no closer to the goals: so would ours
    for _ in range(MAX_ROUNDS if len(sites) == 0 else 0):
        bad = relievable(u)
        if not bad:
            break
        corners = np.unique(m.tets[[k for k, _, _ in bad]])
        new = np.setdiff1d(np.intersect1d(corners, candidates), sites)
        if len(new):
            sites = np.concatenate([sites, new])
            order = np.argsort(sites)
            z = np.concatenate([z.reshape(-1, 3), np.zeros((len(new), 3))])[order].reshape(-1)
            sites = sites[order]
        A = _measure_jacobian(p, loads, result, sites, bad)
        r = np.array([gap for _, _, gap in bad])
        if not np.all(np.isfinite(A)) or not np.any(A):
            break
        dz = np.linalg.lstsq(A, r, rcond=None)[0]      # the minimum-norm load step
        # shortened until the equilibrium it reaches is less far past the goals
        before, step, trial = violation(bad), 1.0, None
        for _ in range(MAX_HALVINGS + 1):
            target.u = u
            try:
                trial = p.solve_target(target, loads.loads(sites, p.force_scale * (z + step * dz).reshape(-1, 3)),
                                       robust=True, base=u)
            except SolverError:
                trial = None
            if trial is not None and violation(relievable(trial.u)) < before:
                break
            step, trial = 0.5 * step, None
        if trial is None:
            break                          # no shorter step gets closer: as near as it goes
        z, result, u = z + step * dz, trial, trial.u
    # the goals are the aim; inside the limits is what a start needs (a tet whose held
    # corners alone stretch it past a goal keeps that)
    if len(sites) == 0 or offending(barrier, u, limits=True):
        return None
    return Relief(result, sites, z)


def violation(bad: list) -> float:
    """How far past their goals the offending tets are: the sum of their squared gaps."""
    return float(sum(gap * gap for _, _, gap in bad))


def _measure_jacobian(p, loads: ControlLoads, result, sites: np.ndarray, bad: list) -> np.ndarray:
    """d (the offending measures) / d z at the equilibrium ``result``: each site's unit
    loads' response through the tangent's factorization, read at the offending tets' corners."""
    m = p.model
    tets = np.array([k for k, _, _ in bad])
    corners = np.unique(m.tets[tets])
    index = {int(n): i for i, n in enumerate(corners)}
    nodal = m.to_nodal(result.u)
    F = deformation_gradients(m.points, m.tets[tets], nodal)
    X = m.points[m.tets[tets]]
    rest_inverse = np.linalg.inv(np.transpose(X[:, 1:] - X[:, :1], (0, 2, 1)))
    grads = [measure_gradient(F[i], rest_inverse[i], kind) for i, (_, kind, _) in enumerate(bad)]
    L = loads.operator(sites) * p.force_scale
    factorization = result.factorization()
    A = np.zeros((len(bad), L.shape[1]))
    for j in range(L.shape[1]):
        du = m.node_values(factorization.solve(L[:, j].toarray().ravel()), corners).reshape(-1, 3)
        for i, k in enumerate(tets):
            A[i, j] = np.sum(grads[i] * du[[index[int(n)] for n in m.tets[k]]])
    return A
