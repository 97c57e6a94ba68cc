r"""Elastodynamics of the flesh: inertia, damping, gravity and sphere contact, implicit in time.

Time integration: both schemes are written as an *incremental potential*, one energy
minimized per step (``StepPotential``) by the Newton of the quasi-static solver
(``fenics_face.solvers.newton``: inexact directions, CG preconditioned with the factorization kept
from earlier in the same step, once a full step has lowered the residual; a shifted
tangent when a direction is not a descent one; backtracking on the energy, without the
full-step rules). The step tangent lives in the symmetric block matrix of the constrained
tangent (``Constraints.tangent_matrix``), the mass, damping and contact terms added to its
upper triangle; on several ranks in DOLFINx's distributed matrix, the terms added to this
rank's rows (their matrices have this rank's dof rows and a column per global dof, and
multiply the whole field: ``FleshDynamics.apply``). With y the step's unknown,

    Phi(y) = Pi(y) + c_M/(2 h^2) |y - y~|_M^2 + c_D/(2 h) |y - u_n|_D^2 - f_g . y + E_c(y; c(t*))

  * ``backward_euler`` (the playback default): y = u_{n+1}, y~ = u_n + h v_n, c_M = c_D = 1,
    t* = t_{n+1}; v_{n+1} = (u_{n+1} - u_n) / h. A minimizer exists for any h, so it is stable
    at any step, and the total energy never increases (for a convex Pi); the price is
    numerical damping: per step the amplitude of a mode of angular frequency w shrinks by
    1/sqrt(1 + (w h)^2). Measured (tests/playback/test_player.py, 2 x 2 x 1 cm block released from
    a ~1 mm shear, 2 ms steps): 31 % of the energy is left after one step, 0.5 % after
    five; at 24-60 fps (w h >> 1 for flesh modes of ~100 Hz) jiggle is gone within a frame.
    Chosen as the default because contact with a stiff penalty excites high frequencies
    that it removes instead of letting them ring.
  * ``midpoint`` (implicit midpoint, symplectic): y = (u_n + u_{n+1}) / 2, y~ = u_n + h/2 v_n,
    c_M = 4, c_D = 2, t* = t_n + h/2; u_{n+1} = 2y - u_n, v_{n+1} = 2(u_{n+1} - u_n)/h - v_n.
    Conserves the energy of a linear system exactly and keeps that of the nonlinear flesh
    bounded (no drift): use it to see the undamped oscillation (the energy test).

Mass: M from the UFL kinetic energy (``forms.inertia``: 1/2 int rho |v|^2, differentiated
twice with ``ufl.derivative``; consistent mass, quadrature degree 2 for P1, 4 for a P2
model, exact either way; everything here takes either model), density 1100 kg/m^3
by default. Damping: optional Rayleigh D = alpha M + beta K_0 (K_0 the tangent at rest,
so D stays positive definite). Gravity: a UFL body force rho g (``forms.inertia``); OFF by
default, because the targets were optimized without gravity and switching it on would
sag the face away from the sculpted shapes; pass e.g. (0, -9.81, 0) m/s^2 in the scene's
up-axis convention to enable it.

Contact with a kinematic rigid sphere (only built when the scene has one; nothing is
compiled or assembled otherwise): the penalty law of ``forms.contact``,
kappa/2 <r - |x - c|>_+^2 per unit area, is applied on the *embedded skin*, vertex-sampled:
E_c = sum_s kappa A_s/2 <r - |x_s - c|>_+^2, x_s = X_s + B u, A_s the lumped (1/3 of the
adjacent triangles) skin area. Reason: the skin vertices are where penetration is measured
and can sit 1-2 mm off the tet boundary, so a facet form on the tet boundary would let
them penetrate by that offset; and with vertex quadrature the Hessian is block diagonal per
skin vertex, so B^T H B only couples nodes of one tet and fits the tangent's sparsity.
The UFL facet form (``forms.contact.sphere_penalty_energy``) is the same law; this is its
vertex-quadrature discretization on the skin surface (FFCx 0.5 has no vertex rule, hence
the NumPy evaluation of the four-line law and its exact derivatives).

Penalty stiffness (automatic): kappa = (lambda + 2 mu)_max / (0.1 * 0.5 mm), i.e. a pressure
as large as the stiffest P-wave modulus (a strain of order 1, far beyond anything a face
does) is balanced at 0.05 mm penetration, a tenth of the 0.5 mm bar. A mesh-size rule
kappa ~ E/h would give penetrations ~ strain * h (mm on face meshes); the mesh size
enters through the vertex spring kappa A_s, whose ratio to the flesh's nodal stiffness
(lambda + 2 mu) h is reported (``conditioning_ratio``; ~20 on the slab).

Surface contact (the lips against each other and the teeth; only when playback is given a
``contact``, e.g. ``fenics_face.fem.surface_contact.SurfaceContact``): any object with
``energy(u)`` (J), ``gradient(u)`` (dof array, N), ``hessian(u)`` (scipy sparse on the dofs,
N/m, exact) and ``collision_free_step(u, du)`` in [0, 1]. It enters the step potential as the
quasi-static solve's contact does, through the same term (``solvers.contact_term.ContactTerm``,
one per constraint set): Phi gets its energy, the gradient its gradient and the step tangent
its exact Hessian in the term's matrix, whose pattern grows by the node pairs the Hessian
couples (they need not share a tet: a lip vertex against the other lip); and the problem's
``max_step`` is the term's collision-free step, from which the Newton's energy search starts
(``solvers.newton.max_step``), so no iterate passes a surface through another. Rigid
obstacles that move (the lower teeth with the jaw) are posed per substep by
``obstacle_poses(t)`` (index -> (R, t)); the start of a step (held nodes at their new
values, teeth at their new pose) must be reachable from the last state without a crossing
(additive CCD over the straight path of every vertex), else the substep is refused and
halved, as is a substep whose end state has an intersection (``has_intersections``). One MPI
rank only (an InputError otherwise).

Substeps (``advance``): a frame is split so that neither the prescribed nodes nor the
sphere move more than ``max_step_displacement_m`` (default 1/4 of the mean tet edge) per
substep, the rest of the frame always in equal substeps at most 0.1 % longer than the step
(one that left a sliver of 1e-6 s at the frame's end failed its Newton solve: the inertia
M/h^2 swamps it); a substep whose Newton solve fails, or whose free nodes move more than that, is
rejected and halved; after easy steps (at most ``EASY_NEWTON_ITERATIONS`` Newton iterations)
the step doubles again (never beyond the frame), and a step below the move rule's (after a
halving here or in the last frame, whose last step is the next frame's first) doubles back
toward it after any substep of at most half Newton's cap, each when the substep's free-node
move, scaled to the longer step, stays within the move limit: the cause of a refusal (a
start the CCD refused as the jaw turns, a solve that wandered) is local in time, and a
frame that stayed at the halved step took 9 substeps where the move rule asks for 4
(docs/results.md, eighth session); with the move required within half the limit instead
of scaled, a step of 3/4 of the rule's moving 0.83 mm of a 1.42 mm limit never grew back,
and 12 frames took 4 substeps where the rule asks for 3 (ninth session).
Newton's cap per substep is 30 iterations: with skin contact the solve wanders while pairs
come into and out of the barrier's range (residuals of 1e-2 to 1e-1 N rising and falling
for 5-15 iterations) before it converges quadratically, and a halved substep wanders as
long (docs/results.md, the lips scene's substeps), so a rejection at a lower cap costs its
iterations and buys nothing.

The start of a substep (``collision_free_start``): the held nodes at their new values and
the free ones at the inertial prediction y0 (u + h v); when the held nodes are far from
their own inertial prediction (the jaw starts, stops or turns; every static substep), also
the linear response of the free nodes to the held nodes' move (``solvers.linear_start``: one
Newton step from the last state with the held jump linear), whichever of the two has the
lower step potential, so that the tets of the jaw band are not distorted at the start.
Units: SI throughout (m, s, kg, N, J).
"""
from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse
import ufl
from mpi4py import MPI
from numpy.typing import ArrayLike
from petsc4py import PETSc

from ..errors import InputError, MaxIterationsReached, NewtonDiverged, SolverError
from ..fem import compat
from ..fem.constraints import Constraints
from ..fem.form_compiler import compile_form
from ..fem.model import FleshModel
from ..fem.skin_sampling import SamplingOperator
from ..fem.symmetric_matrix import add_upper_triangle
from ..forms.inertia import DENSITY_KG_M3, gravity_load, mass_form, mass_measure
from ..solvers.contact_term import ContactTerm
from ..solvers.linear_start import linear_start
from ..solvers.newton import EnergySearch, Gradient, Newton, NewtonResult, TangentDescent, dot, norm

#: The penetration bar (m) the default penalty stiffness is designed for.
PENETRATION_TOLERANCE_M = 0.5e-3
#: Number of contact operators built in this process (a test checks none is built without a sphere).
CONTACT_BUILDS = 0

SCHEMES = ("backward_euler", "midpoint", "static")
#: The linear-response start (``solvers.linear_start``) is tried when the held nodes
#: are more than this fraction of the substep's move limit from their inertial prediction
#: (a jaw that starts, stops or turns); below it the inertial start distorts the jaw band by
#: less than a tenth of what a substep may move, and the response's factorization is not spent.
PREDICTOR_JUMP = 0.1
#: A substep is easy, and the next one doubles (if its free nodes' move, doubled, keeps within
#: the move limit), when its Newton solve took at most this many iterations.
EASY_NEWTON_ITERATIONS = 4


@dataclass
class DynamicsSettings:
    """How the flesh is stepped in time (module docstring).

    Parameters
    ----------
    density_kg_m3 : float
        The flesh density (kg/m^3), > 0.
    scheme : str
        ``"backward_euler"`` or ``"midpoint"``.
    rayleigh_alpha_per_s, rayleigh_beta_s : float
        Rayleigh damping D = alpha M + beta K_0 (1/s and s), >= 0.
    gravity_m_s2 : tuple of float, optional
        The gravitational acceleration (m/s^2); None: no gravity (module docstring).
    max_step_displacement_m : float, optional
        The largest free-node move per substep (m); None: 1/4 of the mean tet edge.
    newton_rtol : float
        Newton's relative tolerance per step.
    max_newton_iterations : int
        Newton's iteration cap per step (module docstring, "Substeps").
    max_substeps_per_frame : int
        A step shorter than the frame over this is a failure.
    """
    density_kg_m3: float = DENSITY_KG_M3
    scheme: str = "backward_euler"          # "backward_euler" | "midpoint"
    rayleigh_alpha_per_s: float = 0.0       # D = alpha M + beta K_0
    rayleigh_beta_s: float = 0.0
    gravity_m_s2: tuple | None = None       # None: no gravity (see module docstring)
    max_step_displacement_m: float | None = None   # None: 1/4 of the mean tet edge
    newton_rtol: float = 1e-9
    max_newton_iterations: int = 30
    max_substeps_per_frame: int = 4096

    def validate(self, source: str = "dynamics settings") -> None:
        """Check the settings.

        Parameters
        ----------
        source : str
            What an error names.

        Raises
        ------
        InputError
            An unknown scheme, a density or damping out of range, bad gravity or a step limit <= 0.
        """
        if self.scheme not in ("backward_euler", "midpoint"):
            raise InputError(source, f"scheme = {self.scheme!r}; use 'backward_euler' or 'midpoint'")
        for name in ("density_kg_m3",):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise InputError(source, f"{name} = {v!r} must be > 0")
        for name in ("rayleigh_alpha_per_s", "rayleigh_beta_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise InputError(source, f"{name} = {v!r} must be >= 0")
        if self.gravity_m_s2 is not None:
            g = np.asarray(self.gravity_m_s2, dtype=float)
            if g.shape != (3,) or not np.all(np.isfinite(g)):
                raise InputError(source, f"gravity_m_s2 = {self.gravity_m_s2!r} must be 3 finite numbers (m/s^2)")
        if self.max_step_displacement_m is not None and not (self.max_step_displacement_m > 0):
            raise InputError(source, "max_step_displacement_m must be > 0 m")


class Sphere:
    """A kinematic rigid sphere: radius and centre path.

    Parameters
    ----------
    radius_m : float
        The radius (m), > 0.
    centre : callable or sequence
        A callable t (s) -> (3,) m, or keyframes [(frame, (x, y, z)), ...] with 1-based frame
        numbers (frame f is at t = (f - 1) / fps), linearly interpolated and held before the
        first / after the last.
    stiffness_n_m3 : float, optional
        The penalty stiffness (N/m^3); None picks it automatically (module docstring).
    source : str
        What an error names.

    Raises
    ------
    InputError
        A bad radius, stiffness or centre path.
    """

    def __init__(self, radius_m: float, centre: Callable[[float], ArrayLike] | Sequence,
                 stiffness_n_m3: float | None = None, source: str = "sphere"):
        if not (isinstance(radius_m, (int, float)) and math.isfinite(radius_m) and radius_m > 0):
            raise InputError(source, f"radius {radius_m!r} m must be > 0 and finite")
        self.radius_m = float(radius_m)
        self.stiffness_n_m3 = stiffness_n_m3
        if stiffness_n_m3 is not None and not (math.isfinite(stiffness_n_m3) and stiffness_n_m3 > 0):
            raise InputError(source, f"stiffness {stiffness_n_m3!r} N/m^3 must be > 0")
        if callable(centre):
            self._fn, self._keys = centre, None
        else:
            try:
                frames = np.array([float(f) for f, _ in centre])
                xyz = np.array([np.asarray(c, dtype=float) for _, c in centre])
            except (TypeError, ValueError):
                raise InputError(source, "centre must be a function of time or [(frame, (x, y, z)), ...]") from None
            if len(frames) == 0 or xyz.shape != (len(frames), 3) or not np.all(np.isfinite(xyz)) \
                    or not np.all(np.isfinite(frames)):
                raise InputError(source, "centre keyframes need finite frame numbers and (x, y, z) in m")
            if np.any(np.diff(frames) <= 0):
                raise InputError(source, "centre keyframe frames must increase strictly")
            self._fn, self._keys = None, (frames, xyz)

    def centre_at(self, t: float, fps: float) -> np.ndarray:
        """The centre at time t.

        Parameters
        ----------
        t : float
            Time (s).
        fps : float
            Frames per second (keyframes are in frames).

        Returns
        -------
        numpy.ndarray
            Shape (3,), m.

        Raises
        ------
        InputError
            A centre function that returns anything but 3 finite numbers.
        """
        if self._fn is not None:
            c = np.asarray(self._fn(float(t)), dtype=float)
            if c.shape != (3,) or not np.all(np.isfinite(c)):
                raise InputError("sphere", f"centre function returned {c!r} at t = {t} s; need 3 finite numbers (m)")
            return c
        frames, xyz = self._keys
        f = 1.0 + t * fps
        return np.array([np.interp(f, frames, xyz[:, k]) for k in range(3)])


def largest_node_move(comm: MPI.Comm, a: np.ndarray, b: np.ndarray, dofs: np.ndarray) -> float:
    """The largest length (m) of b - a over the nodes of ``dofs`` (this rank's, whole nodes of
    3 dofs, node-major), over every rank of ``comm`` (collective: the substep and start
    decisions taken from it are the same on every rank, whichever rank owns the nodes).
    0 where no rank has a node."""
    local = float(np.linalg.norm((b[dofs] - a[dofs]).reshape(-1, 3), axis=1).max(initial=0.0))
    return local if comm.size == 1 else comm.allreduce(local, op=MPI.MAX)


def lumped_vertex_areas(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """1/3 of the area of the triangles around each vertex; isolated vertices get the mean.

    Parameters
    ----------
    vertices : numpy.ndarray
        Shape (n, 3), m.
    triangles : numpy.ndarray
        Shape (t, 3).

    Returns
    -------
    numpy.ndarray
        Shape (n,), m^2.
    """
    v = np.asarray(vertices, float)
    t = np.asarray(triangles, np.int64).reshape(-1, 3)
    area = 0.5 * np.linalg.norm(np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]]), axis=1)
    out = np.zeros(len(v))
    for k in range(3):
        np.add.at(out, t[:, k], area / 3.0)
    if np.any(out <= 0):
        out[out <= 0] = out[out > 0].mean() if np.any(out > 0) else 1e-6
    return out


def automatic_penalty_stiffness(model: FleshModel) -> float:
    """kappa (N/m^3) = (lambda + 2 mu)_max / (0.1 * PENETRATION_TOLERANCE_M).

    Parameters
    ----------
    model : FleshModel
        Its material sets the P-wave modulus lambda + 2 mu.

    Returns
    -------
    float
    """
    p_wave = float(np.max(model.material.lam + 2.0 * model.material.mu))
    return p_wave / (0.1 * PENETRATION_TOLERANCE_M)


class SkinSphereContact:
    """The sphere penalty on the embedded skin vertices (the vertex-sampled ``forms.contact`` law).

    Parameters
    ----------
    model : FleshModel
        The flesh model.
    sampler : SamplingOperator
        B of the skin vertices.
    triangles : numpy.ndarray
        The skin's triangles (for the vertex areas).
    sphere : Sphere
        The sphere; its stiffness, or the automatic one.
    """

    def __init__(self, model: FleshModel, sampler: SamplingOperator, triangles: np.ndarray, sphere: Sphere):
        global CONTACT_BUILDS
        CONTACT_BUILDS += 1
        self.model = model
        self.B = sampler.matrix.tocsr()
        self.BT = self.B.T.tocsr()
        self.B_global = sampler.global_matrix.tocsr()
        self.X = sampler.rest_positions
        self.radius = sphere.radius_m
        self.stiffness = sphere.stiffness_n_m3 or automatic_penalty_stiffness(model)
        self.area = lumped_vertex_areas(self.X, triangles)
        self.spring = self.stiffness * self.area          # N/m per vertex
        edges = model.points[model.tets[:, [1, 2, 3, 2, 3, 3]]] - model.points[model.tets[:, [0, 0, 0, 1, 1, 2]]]
        h = float(np.mean(np.linalg.norm(edges, axis=-1)))
        p_wave = float(np.max(model.material.lam + 2.0 * model.material.mu))
        self.conditioning_ratio = float(np.mean(self.spring)) / (p_wave * h)
        self.centre = np.zeros(3)

    def _gaps(self, u):
        x = self.X + self.model.sum_over_ranks(self.B @ u).reshape(-1, 3)
        d = x - self.centre
        dist = np.linalg.norm(d, axis=1)
        return d, dist, np.maximum(self.radius - dist, 0.0)

    def max_penetration(self, u: np.ndarray) -> float:
        """The deepest skin vertex inside the sphere (m; 0 when none is).

        Parameters
        ----------
        u : numpy.ndarray
            A displacement dof array (m).

        Returns
        -------
        float
        """
        return float(self._gaps(u)[2].max(initial=0.0))

    def energy(self, u: np.ndarray) -> float:
        """The penalty energy (J).

        Parameters
        ----------
        u : numpy.ndarray
            A displacement dof array (m).

        Returns
        -------
        float
        """
        _, _, pen = self._gaps(u)
        return float(0.5 * np.sum(self.spring * pen**2))

    def gradient(self, u: np.ndarray) -> np.ndarray:
        """The penalty energy's gradient (N).

        Parameters
        ----------
        u : numpy.ndarray
            A displacement dof array (m).

        Returns
        -------
        numpy.ndarray
            A dof array.
        """
        d, dist, pen = self._gaps(u)
        act = pen > 0
        if not np.any(act):
            return np.zeros(self.B.shape[1])
        g = np.zeros_like(d)
        n = d[act] / np.maximum(dist[act], 1e-300)[:, None]
        g[act] = -(self.spring[act] * pen[act])[:, None] * n
        return self.BT @ g.reshape(-1)

    def hessian(self, u: np.ndarray) -> scipy.sparse.csr_matrix | None:
        """B^T H B, the penalty's Hessian (N/m).

        Parameters
        ----------
        u : numpy.ndarray
            A displacement dof array (m).

        Returns
        -------
        scipy.sparse.csr_matrix or None
            This rank's dof rows, a column per global dof; None when no vertex is in contact.
        """
        d, dist, pen = self._gaps(u)
        act = np.flatnonzero(pen > 0)
        if len(act) == 0:
            return None
        r = np.maximum(dist[act], 1e-300)
        n = d[act] / r[:, None]
        k = self.spring[act]
        nn = n[:, :, None] * n[:, None, :]
        blocks = k[:, None, None] * (nn - (pen[act] / r)[:, None, None] * (np.eye(3) - nn))
        rows = (3 * act[:, None, None] + np.arange(3)[None, :, None]).repeat(3, axis=2)
        cols = (3 * act[:, None, None] + np.arange(3)[None, None, :]).repeat(3, axis=1)
        m = self.B.shape[0]
        H = scipy.sparse.csr_matrix((blocks.ravel(), (rows.ravel(), cols.ravel())), shape=(m, m))
        return (self.BT @ H @ self.B_global).tocsr()


@dataclass
class AdvanceInfo:
    """What one ``FleshDynamics.advance`` did.

    Parameters
    ----------
    substeps : int
        Accepted substeps.
    rejected : int
        Substeps rejected (and retried at half the length).
    newton_iterations : int
        Newton iterations over the accepted substeps.
    max_penetration_m : float
        The deepest skin penetration over the substeps (m).
    last_step_s : float
        The last substep length (s), the next frame's hint.
    """
    substeps: int
    rejected: int
    newton_iterations: int
    max_penetration_m: float     # largest over the substeps
    last_step_s: float


class FleshDynamics:
    """State (u, v, t) of the flesh and its implicit time steps (module docstring).

    Parameters
    ----------
    model : FleshModel
        The flesh model, on one rank or many.
    settings : DynamicsSettings, optional
        The defaults when omitted.
    sampler : SamplingOperator, optional
        B of the skin vertices (needed for contact).
    skin_triangles : numpy.ndarray, optional
        The skin's triangles (needed for contact).
    sphere : Sphere, optional
        A sphere the skin collides with.
    fps : float
        Frames per second of the sphere's keyframes.
    clamped_nodes : numpy.ndarray, optional
        (P2) The constrained nodes between which edge nodes are held too (playback: the skull
        layer); None holds the edges between any constrained nodes (``fem.constraints``).
    contact : SurfaceContact-like, optional
        Barrier contact of the skin with itself and rigid obstacles (module docstring).

    Raises
    ------
    InputError
        Bad settings, a sphere without the skin, or surface contact on several ranks.
    """

    def __init__(self, model: FleshModel, settings: DynamicsSettings | None = None, *,
                 sampler: SamplingOperator | None = None, skin_triangles: np.ndarray | None = None,
                 sphere: Sphere | None = None, fps: float = 24.0,
                 clamped_nodes: np.ndarray | None = None, contact=None):
        if contact is not None and model.comm.size > 1:
            raise InputError("contact", "skin contact runs on one MPI rank; play this scene without mpirun")
        self.model = model
        self.clamped_nodes = None if clamped_nodes is None else np.unique(np.asarray(clamped_nodes, dtype=np.int64))
        self.s = settings or DynamicsSettings()
        self.s.validate()
        self.fps = float(fps)
        V, mesh = model.V, model.mesh
        dxm = mass_measure(mesh, 2 * model.degree)       # exact: rho v.w is of degree 2p
        self.rho = compat.constant(mesh, self.s.density_kg_m3)
        velocity = compat.function(V, "velocity")
        test, trial = ufl.TestFunction(V), ufl.TrialFunction(V)
        self.M = compat.assemble_scipy_matrix(compile_form(mass_form(velocity, self.rho, dxm, test, trial)))
        n = model.num_dofs
        self.gravity_force = np.zeros(n)
        if self.s.gravity_m_s2 is not None and np.any(np.asarray(self.s.gravity_m_s2) != 0):
            g = compat.constant(mesh, np.asarray(self.s.gravity_m_s2, dtype=float))
            self.gravity_force = compat.assemble_vector_array(
                compile_form(gravity_load(model.u, self.rho, g, dxm, test)))
        self.D = None
        if self.s.rayleigh_alpha_per_s > 0 or self.s.rayleigh_beta_s > 0:
            u_keep = model.displacement()
            model.set_displacement(np.zeros(n))
            K0 = compat.petsc_to_scipy(model.assemble_tangent())
            model.set_displacement(u_keep)
            self.D = (self.s.rayleigh_alpha_per_s * self.M + self.s.rayleigh_beta_s * K0).tocsr()
        self.contact = None
        self.sampler = sampler
        if sphere is not None:
            if sampler is None or skin_triangles is None:
                raise InputError("sphere", "contact needs the skin (sampling operator and triangles)")
            self.contact = SkinSphereContact(model, sampler, skin_triangles, sphere)
            self.contact.centre = sphere.centre_at(0.0, self.fps)
        self.sphere = sphere
        edges = model.points[model.tets[:, 1:]] - model.points[model.tets[:, :1]]
        self.mean_edge_m = float(np.mean(np.linalg.norm(edges, axis=-1)))
        self.max_step_m = self.s.max_step_displacement_m or 0.25 * self.mean_edge_m
        self.u = np.zeros(n)
        self.v = np.zeros(n)
        self.t = 0.0
        #: an extra external nodal load on the free nodes (N): a dof array, a function of the
        #: time (s) giving one, evaluated at each step's t* (``external_force_at``), or None;
        #: playback drives the kernel sites and holds released control nodes with it
        #: (fenics_face.playback.player)
        self.external_force: np.ndarray | Callable[[float], np.ndarray] | None = None
        #: the skin's barrier contact (module docstring), or None
        self.surface_contact = contact
        #: t (s) -> {obstacle index: (R (3, 3), t (3,) m)}: the moving obstacles' poses, or None
        self.obstacle_poses: Callable[[float], Mapping[int, tuple]] | None = None
        # The constraints of each constraint set met so far, the step tangent's matrix for
        # the current one (made when the set changes; without surface contact), and the
        # surface contact's term of each set (it holds that set's matrix).
        self._constraints: dict[bytes, Constraints] = {}
        self._T = None
        self._T_key = None
        self._contact_terms: dict[bytes, ContactTerm] = {}
        #: Newton for the step potential: inexact directions, backtracking on the energy from
        #: the problem's step cap (the surface contact's collision-free step)
        self.newton = Newton(TangentDescent(), EnergySearch(full_step_rules=False))
        #: counts over this object's life: factorizations, preconditioned CG products
        self.factorizations = 0
        self.cg_iterations = 0

    @property
    def inexact_directions(self) -> bool:
        """True (the default): inexact Newton directions; False: every direction exact."""
        return self.newton.descent.inexact

    @inexact_directions.setter
    def inexact_directions(self, value: bool) -> None:
        self.newton.descent.inexact = bool(value)

    # ------------------------------------------------------------------ energies
    def apply(self, A: scipy.sparse.spmatrix, d: np.ndarray) -> np.ndarray:
        """A d for a matrix of this rank's dof rows and a column per global dof (M, D, the contact Hessian).

        Parameters
        ----------
        A : scipy.sparse.spmatrix
            The matrix.
        d : numpy.ndarray
            A dof array.

        Returns
        -------
        numpy.ndarray
            A dof array.
        """
        return A @ self.model.global_dofs(d)

    def kinetic_energy(self, v: np.ndarray | None = None) -> float:
        """1/2 v . M v (J).

        Parameters
        ----------
        v : numpy.ndarray, optional
            A velocity dof array (m/s); the current one when omitted.

        Returns
        -------
        float
        """
        v = self.v if v is None else v
        return 0.5 * dot(self.model.comm, v, self.apply(self.M, v))

    def total_energy(self, t: float | None = None) -> float:
        """Kinetic + elastic + gravity (+ sphere contact at t, + surface contact) energy (J).

        Parameters
        ----------
        t : float, optional
            The time (s) of the sphere's position; the current time when omitted.

        Returns
        -------
        float
        """
        self.model.set_displacement(self.u)
        e = self.kinetic_energy() + self.model.energy() - dot(self.model.comm, self.gravity_force, self.u)
        if self.contact is not None:
            self.contact.centre = self.sphere.centre_at(self.t if t is None else t, self.fps)
            e += self.contact.energy(self.u)
        if self.surface_contact is not None:
            e += self.surface_contact.energy(self.u)
        return e

    def skin_penetration(self, u: np.ndarray | None = None, t: float | None = None) -> float:
        """The deepest skin penetration (m) into the sphere at time t (0 without a sphere).

        Parameters
        ----------
        u : numpy.ndarray, optional
            A displacement dof array (m); the current one when omitted.
        t : float, optional
            Time (s); the current one when omitted.

        Returns
        -------
        float
        """
        if self.contact is None:
            return 0.0
        self.contact.centre = self.sphere.centre_at(self.t if t is None else t, self.fps)
        return self.contact.max_penetration(self.u if u is None else u)

    # ------------------------------------------------------------------ the step potential
    def constraints(self, constrained_nodes: np.ndarray) -> Constraints:
        """The Constraints of this set of constrained nodes (kept per set).

        Parameters
        ----------
        constrained_nodes : numpy.ndarray
            Input node ids.

        Returns
        -------
        Constraints
        """
        nodes = np.unique(np.asarray(constrained_nodes, dtype=np.int64))
        key = nodes.tobytes()
        if key not in self._constraints:
            self._constraints[key] = Constraints(self.model, nodes, self.clamped_nodes)
        return self._constraints[key]

    def step_tangent_matrix(self, constraints: Constraints) -> PETSc.Mat:
        """The symmetric block matrix of the step tangent for this constraint set, without
        surface contact (made when the set changes; with it, the set's ``contact_term``
        holds the matrix).

        Parameters
        ----------
        constraints : Constraints
            The constraint set.

        Returns
        -------
        petsc4py.PETSc.Mat
        """
        key = constraints.nodes.tobytes()
        if key != self._T_key:
            if self._T is not None:
                self._T.destroy()
            self._T = constraints.tangent_matrix()
            self._T_key = key
        return self._T

    def contact_term(self, constraints: Constraints) -> ContactTerm | None:
        """The surface contact as a term of the step potential for this constraint set (kept
        per set: its tangent matrix's pattern holds every contact coupling the set has
        seen), or None without surface contact.

        Parameters
        ----------
        constraints : Constraints
            The constraint set (from ``constraints``).

        Returns
        -------
        ContactTerm or None
        """
        if self.surface_contact is None:
            return None
        key = constraints.nodes.tobytes()
        if key not in self._contact_terms:
            self._contact_terms[key] = ContactTerm(self.surface_contact, constraints)
        return self._contact_terms[key]

    # ------------------------------------------------------------------ one step
    def step(self, h: float, prescribed: np.ndarray, constrained_nodes: np.ndarray,
             scheme: str | None = None, max_iterations: int | None = None) -> NewtonResult:
        """Advance (u, v, t) by h.

        Parameters
        ----------
        h : float
            The step (s).
        prescribed : numpy.ndarray
            Dof array of u at t + h on the constrained nodes (m; other entries ignored).
        constrained_nodes : numpy.ndarray
            Input node ids held.
        scheme : str, optional
            The settings' scheme when omitted; ``"static"`` solves equilibrium at t + h (no inertia).
        max_iterations : int, optional
            Newton's cap; the settings' when omitted.

        Returns
        -------
        NewtonResult
            The Newton result of the step's minimization.

        Raises
        ------
        SolverError
            Newton failed, or the step produced non-finite values (NewtonDiverged).
        InputError
            An unknown scheme.
        """
        scheme = scheme or self.s.scheme
        constraints = self.constraints(constrained_nodes)
        cdofs = constraints.vertex_dofs
        u, v = self.u, self.v
        tstar, y0, quads, target = self._scheme_terms(scheme, h, prescribed, cdofs)
        f_ext = self.external_force_at(tstar)
        lin = -self.gravity_force if f_ext is None else -(self.gravity_force + f_ext)
        if self.contact is not None:
            self.contact.centre = self.sphere.centre_at(tstar, self.fps)
        problem = StepPotential(self, constraints, quads, lin)
        start = self.collision_free_start(problem, u, y0, target, tstar)
        result = self.newton.run(problem, start, rtol=self.s.newton_rtol, atol=1e-14,
                                 max_iterations=max_iterations or self.s.max_newton_iterations)
        self.factorizations += result.factorizations
        self.cg_iterations += result.cg_iterations
        result.raise_on_failure()
        y = result.u
        if scheme == "midpoint":
            u_new = 2.0 * y - u
            v_new = 2.0 * (u_new - u) / h - v
        else:
            u_new = y
            v_new = (u_new - u) / h if scheme == "backward_euler" else np.zeros_like(u)
        u_new[cdofs] = prescribed[cdofs]
        if scheme != "static":
            v_new[cdofs] = (prescribed[cdofs] - u[cdofs]) / h   # the prescribed (secant) velocity
        finite = bool(np.all(np.isfinite(u_new)) and np.all(np.isfinite(v_new)))
        if not (finite if self.model.comm.size == 1 else self.model.comm.allreduce(finite, op=MPI.LAND)):
            raise NewtonDiverged("the step produced non-finite displacements")
        self.u, self.v, self.t = u_new, v_new, self.t + h
        self.pose_obstacles(self.t)
        return result

    def external_force_at(self, t: float) -> np.ndarray | None:
        """The extra external load (dof array, N) at time ``t`` (s), or None (``external_force``)."""
        f = self.external_force
        return f(t) if callable(f) else f

    def _scheme_terms(self, scheme: str, h: float, prescribed: np.ndarray, cdofs: np.ndarray):
        """The step's (t*, start y0, quadratic terms, held values at t*) of ``scheme`` (``step``)."""
        u, v = self.u, self.v
        quads = []
        target = np.zeros_like(u)
        if scheme == "backward_euler":
            tstar = self.t + h
            y0 = u + h * v
            quads.append((self.M / h**2, y0.copy()))
            if self.D is not None:
                quads.append((self.D / h, u))
            target[cdofs] = prescribed[cdofs]
        elif scheme == "midpoint":
            tstar = self.t + 0.5 * h
            y0 = u + 0.5 * h * v
            quads.append((4.0 * self.M / h**2, y0.copy()))
            if self.D is not None:
                quads.append((2.0 * self.D / h, u))
            target[cdofs] = 0.5 * (u[cdofs] + prescribed[cdofs])
        elif scheme == "static":
            tstar = self.t + h
            y0 = u.copy()
            target[cdofs] = prescribed[cdofs]
        else:
            raise InputError("dynamics", f"unknown scheme {scheme!r}; use one of {SCHEMES}")
        return tstar, y0, quads, target

    def pose_obstacles(self, t: float) -> None:
        """Place the moving obstacles of the surface contact at their poses at time ``t`` (s).

        Parameters
        ----------
        t : float
            Time (s).
        """
        if self.obstacle_poses is None or self.surface_contact is None:
            return
        for index, (R, tr) in self.obstacle_poses(t).items():
            self.surface_contact.set_obstacle_pose(index, R, tr)

    def collision_free_start(self, problem: "StepPotential", u: np.ndarray, y0: np.ndarray, target: np.ndarray,
                             t_new: float) -> np.ndarray:
        """A step's start, the held dofs at ``target``, reachable from ``u`` without a crossing.

        The candidates: the linear response of the free dofs to the held dofs' move from u
        (``solvers.linear_start``: one Newton step of the step potential from the last
        state, the obstacles at the current time's poses as u is, with the held dofs' jump
        taken as linear; its free nodes move with the jaw and take up the inertial
        imbalance, so the tets of the jaw band are not distorted at the start) and the
        inertial prediction ``constraints.start(y0, target)``, the one of lower step
        potential first; then ``constraints.start(u, target)`` (the free dofs left where they
        are). Without surface contact the first is taken. With it, the moving obstacles are
        left at their poses at ``t_new``, and the first candidate is taken whose straight
        path of every collision-mesh vertex, from the skin at ``u`` and the obstacles at the
        current time's poses to the skin at the start and the obstacles at ``t_new``'s, is
        free (additive CCD).

        Parameters
        ----------
        problem : StepPotential
            The step's potential (its constraints hold the held dofs).
        u : numpy.ndarray
            The last state (m), intersection-free.
        y0 : numpy.ndarray
            The predicted state (m).
        target : numpy.ndarray
            The held dofs' new values (m; other entries not used).
        t_new : float
            The time (s) of the step's obstacle poses.

        Returns
        -------
        numpy.ndarray
            The first start whose path is free.

        Raises
        ------
        SolverError
            None is: the held nodes or the obstacles would pass through the skin (the
            caller halves the substep).
        """
        constraints = problem.constraints
        c = self.surface_contact
        if c is not None:
            self.pose_obstacles(self.t)
        candidates = [constraints.start(y0, target)]
        cdofs = constraints.vertex_dofs
        jump = largest_node_move(problem.comm, y0, target, cdofs)
        predicted = None
        if jump > PREDICTOR_JUMP * self.max_step_m:
            predicted = linear_start(problem, u, constraints.start(u, target))
        if predicted is not None:
            self.factorizations += 1
            if c is not None:
                self.pose_obstacles(t_new)
            energies = [problem.potential(y) if c is None or not c.has_intersections(y) else math.inf
                        for y in (predicted, candidates[0])]
            if math.isfinite(energies[0]) and not energies[0] > energies[1]:
                candidates.insert(0, predicted)
        if c is None:
            return candidates[0]
        import ipctk

        self.pose_obstacles(self.t)
        V0 = c.vertices(u)
        self.pose_obstacles(t_new)
        for candidate in candidates + [constraints.start(u, target)]:
            alpha = ipctk.compute_collision_free_stepsize(c.mesh, V0, c.vertices(candidate),
                                                          narrow_phase_ccd=ipctk.AdditiveCCD())
            if alpha >= 1.0:
                return candidate
        raise SolverError(f"the held nodes or the teeth would pass through the skin between t = {self.t:.5f} s "
                          f"and {t_new:.5f} s")

    def max_increment(self, u_before: np.ndarray, constrained_nodes: np.ndarray) -> float:
        """The largest nodal displacement change (m) of the free nodes from ``u_before`` to u.

        Parameters
        ----------
        u_before : numpy.ndarray
            A displacement dof array (m).
        constrained_nodes : numpy.ndarray
            Input node ids held (left out).

        Returns
        -------
        float
        """
        free_nodes = self.constraints(constrained_nodes).free.reshape(-1, 3)[:, 0]
        return largest_node_move(self.model.comm, u_before, self.u, np.flatnonzero(np.repeat(free_nodes, 3)))

    # ------------------------------------------------------------------ adaptive substeps
    def advance(self, t_end: float, prescribed_at: Callable[[float], np.ndarray], constrained_nodes: np.ndarray, *,
                scheme: str | None = None,
                h_hint: float | None = None) -> AdvanceInfo:
        """Advance to t_end with automatically chosen substeps (module docstring).

        Parameters
        ----------
        t_end : float
            The time to reach (s), after the current one.
        prescribed_at : callable
            ``prescribed_at(t)`` gives the dof array prescribed at time t (m; the constrained
            entries matter).
        constrained_nodes : numpy.ndarray
            Input node ids held.
        scheme : str, optional
            As in ``step``.
        h_hint : float, optional
            A first substep (s), e.g. the last frame's ``AdvanceInfo.last_step_s``.

        Returns
        -------
        AdvanceInfo

        Raises
        ------
        MaxIterationsReached
            The step had to shrink below (t_end - t) / max_substeps_per_frame.
        InputError
            t_end not after the current time.
        """
        t0 = self.t
        span = t_end - t0
        if span <= 0:
            raise InputError("dynamics", f"t_end = {t_end} s is not after t = {t0} s")
        cdofs = self.model.node_dofs(np.unique(np.asarray(constrained_nodes, dtype=np.int64)))
        p0, p1 = prescribed_at(t0), prescribed_at(t_end)
        move = largest_node_move(self.model.comm, p0, p1, cdofs)
        if self.contact is not None:
            move = max(move, float(np.linalg.norm(self.sphere.centre_at(t_end, self.fps)
                                                  - self.sphere.centre_at(t0, self.fps))))
        n0 = max(1, math.ceil(move / self.max_step_m))
        h = h_rule = span / n0
        if h_hint is not None:
            h = min(h, max(h_hint, span / self.s.max_substeps_per_frame))
        h_min = span / self.s.max_substeps_per_frame
        substeps = rejected = newton = 0
        worst_pen = 0.0
        while self.t < t_end - 1e-12 * span:
            remaining = t_end - self.t
            h = remaining / max(1, math.ceil(remaining / h - 1e-3))   # equal steps to t_end: no sliver of a step
            saved = (self.u.copy(), self.v.copy(), self.t)
            try:
                info = self.step(h, prescribed_at(self.t + h), constrained_nodes, scheme)
                increment = self.max_increment(saved[0], constrained_nodes)
                ok = increment <= self.max_step_m and not (
                    self.surface_contact is not None and self.surface_contact.has_intersections(self.u))
                newton += info.iterations
            except SolverError:
                ok, info = False, None
            if not ok:
                self.u, self.v, self.t = saved
                if self.surface_contact is not None:
                    self.pose_obstacles(self.t)
                rejected += 1
                h *= 0.5
                if h < h_min:
                    raise MaxIterationsReached(
                        f"time step fell below {h_min:.3g} s between t = {t0:.4f} s and {t_end:.4f} s "
                        f"(Newton failures or free nodes moving more than {self.max_step_m * 1e3:.2f} mm per step)")
                continue
            substeps += 1
            worst_pen = max(worst_pen, self.skin_penetration())
            # a longer step when this one's move, scaled to it, keeps within the limit: doubled
            # after an easy solve, back toward the move rule's step after a halving
            longer = min(2.0 * h, span) if info.iterations <= EASY_NEWTON_ITERATIONS else \
                min(2.0 * h, h_rule) if info.iterations <= self.s.max_newton_iterations // 2 else h
            if longer > h and increment * longer / h < self.max_step_m:
                h = longer
        self.t = t_end
        return AdvanceInfo(substeps, rejected, newton, worst_pen, h)


class StepPotential:
    """The incremental potential Phi(y) of one time step (module docstring) as an energy problem.

    The problem ``fenics_face.solvers.newton`` minimizes; with surface contact its
    ``max_step`` is the contact term's collision-free step (``ContactTerm.max_step``), which
    caps Newton's line search.

    Parameters
    ----------
    dynamics : FleshDynamics
        The model, the contacts and the matrix products.
    constraints : Constraints
        The held dofs.
    quads : list of (scipy.sparse.spmatrix, numpy.ndarray)
        Pairs (A, c) of terms 1/2 |y - c|_A^2.
    lin : numpy.ndarray
        A linear term lin . y (N).
    """

    def __init__(self, dynamics: FleshDynamics, constraints: Constraints,
                 quads: list[tuple[scipy.sparse.spmatrix, np.ndarray]], lin: np.ndarray):
        self.model = dynamics.model
        self.comm = self.model.comm
        self.constraints = constraints
        self.free = constraints.free
        self.quads, self.lin, self.contact = quads, lin, dynamics.contact
        #: the skin's barrier contact as a term of this constraint set, or None
        self.contact_term = dynamics.contact_term(constraints)
        #: newton.max_step: the collision-free step with surface contact, else no cap
        self.max_step = None if self.contact_term is None else self.contact_term.max_step
        self._dynamics = dynamics

    def potential(self, y: np.ndarray) -> float:
        """Phi(y) (J).

        Parameters
        ----------
        y : numpy.ndarray
            The step's unknown, a displacement dof array (m).

        Returns
        -------
        float
        """
        self.model.set_displacement(y)
        e = self.model.energy() + dot(self.comm, self.lin, y)
        for A, c in self.quads:
            d = y - c
            e += 0.5 * dot(self.comm, d, self._dynamics.apply(A, d))
        if self.contact is not None:
            e += self.contact.energy(y)
        if self.contact_term is not None:
            e += self.contact_term.energy(y)
        return e

    def gradient(self, y: np.ndarray) -> Gradient:
        """dPhi/dy, zero on the held dofs.

        Parameters
        ----------
        y : numpy.ndarray
            The step's unknown, a displacement dof array (m).

        Returns
        -------
        Gradient
            The gradient (N) and its scale: the larger of the internal forces' norm and that of
            the other terms.
        """
        self.model.set_displacement(y)
        f_int = self.model.internal_force()
        g = f_int + self.lin
        for A, c in self.quads:
            g += self._dynamics.apply(A, y - c)
        if self.contact is not None:
            g += self.contact.gradient(y)
        if self.contact_term is not None:
            g += self.contact_term.gradient(y)
        scale = max(norm(self.comm, f_int), norm(self.comm, g - f_int))
        g[~self.free] = 0.0
        return Gradient(g, scale)

    def tangent_product(self, y: np.ndarray, d: np.ndarray) -> np.ndarray:
        """K(y) d: the step tangent at y without constraints (flesh, the quadratic terms'
        matrices, the sphere's and the surface contact's Hessians, the held rows and
        columns included) times a dof array, for ``solvers.linear_start``.

        Parameters
        ----------
        y : numpy.ndarray
            The step's unknown, a displacement dof array (m).
        d : numpy.ndarray
            A dof array (m).

        Returns
        -------
        numpy.ndarray
            A dof array (N).
        """
        self.model.set_displacement(y)
        Kd = self.model.tangent_scipy() @ self.model.global_dofs(d)
        for A, _ in self.quads:
            Kd += self._dynamics.apply(A, d)
        surface = None if self.contact_term is None else self.contact_term.contact
        for contact in (self.contact, surface):
            H = None if contact is None else contact.hessian(y)
            if H is not None:
                Kd += H @ self.model.global_dofs(d)
        return Kd

    def tangent(self, y: np.ndarray) -> PETSc.Mat:
        """The step tangent at y.

        The flesh tangent and the surface contact's exact Hessian (``ContactTerm.tangent``,
        in its matrix; without surface contact the set's ``step_tangent_matrix``), plus the
        quadratic terms' matrices and the sphere's Hessian (coupling only nodes of one tet:
        inside the tet pattern).

        Parameters
        ----------
        y : numpy.ndarray
            The step's unknown, a displacement dof array (m).

        Returns
        -------
        petsc4py.PETSc.Mat
            The step tangent matrix, held rows and columns identity (N/m).
        """
        self.model.set_displacement(y)
        if self.contact_term is not None:
            T = self.contact_term.tangent(y, self.constraints.assemble_tangent)
        else:
            T = self.constraints.assemble_tangent(self._dynamics.step_tangent_matrix(self.constraints))
        extra = None
        for A, _ in self.quads:
            extra = A if extra is None else extra + A
        if self.contact is not None:
            H = self.contact.hessian(y)
            if H is not None:
                extra = H if extra is None else extra + H
        if extra is not None:
            rows = scipy.sparse.diags(self.free.astype(float))
            columns = scipy.sparse.diags(self.model.global_dofs(self.free.astype(float)))
            if self.comm.size == 1:
                add_upper_triangle(T, (rows @ extra @ columns).tocsr())
            else:        # DOLFINx's matrix: this rank's rows, global columns, inside its pattern
                add = (rows @ extra @ columns).tocsr()
                T.setValuesCSR(add.indptr.astype(PETSc.IntType), add.indices.astype(PETSc.IntType), add.data,
                               addv=PETSc.InsertMode.ADD_VALUES)
                T.assemble()
        return T
