"""Contact of an embedded skin surface with itself and with rigid obstacles (IPC barrier).

The skin is a triangle surface that is not part of the tet mesh: its vertex positions are

    x(u) = X + B u          (m; B the sampling operator, fenics_face.fem.skin_sampling)

with u the model's displacement dof array and B (3 n_skin x n_dofs) sparse, vertex-major
(rows 3 i .. 3 i + 2 are skin vertex i's x, y, z). Obstacles (the teeth) are triangle
surfaces whose vertices do not depend on u; each has a rigid pose (rotation R, translation
t: positions R Y + t of its rest vertices Y) set by the caller between solves.

The contact energy is the IPC Toolkit's barrier potential (``ipctk``) over one collision
mesh made of the skin and the obstacles' vertices (skin first), with obstacle-obstacle
pairs filtered out:

    E_c(u) = kappa * sum_k w_k * dhat * b(d_k / dhat),   b(s) = -(s^2 - 1)^2 ln(s^2)

over the primitive pairs k (vertex-face, edge-edge and their degenerate cases) closer than
dhat, with d_k their distance (m), w_k their area weight (m^2, barycentric areas of the rest
collision mesh) and b the clamped log barrier of squared distances, normalised to be
dimensionless (ipctk's "physical barrier"). So kappa is a pressure (Pa): the contact
pressure at gap d is kappa |b'(d / dhat)|, 0.84 kappa at d = 0.8 dhat and 4.3 kappa at
d = dhat / 2, and it grows without bound as d -> 0, so surfaces never touch.

Choice of kappa and dhat. ``barrier_stiffness`` takes kappa = scale * E with E the flesh's
Young's modulus (Pa) and scale 1 by default: a contact pressure of 0.1 E to 0.3 E (10-30 %
compression) then holds the surfaces 0.88-0.92 dhat apart. There the barrier's stiffness
per area, kappa b'' / dhat with b'' = 3.5-5 (at s = 0.92-0.88), is (h / dhat) b'' times the
flesh's E / h for tets of size h: stiffer than the flesh (about 50 times for dhat = h / 10)
but not by orders of magnitude, which a larger scale would give. dhat (m) is the visible
gap of surfaces in contact; it must be smaller than the distance between any two
non-adjacent skin primitives at rest (else the rest state carries contact forces: see
``rest_collisions``). DEFAULT_DHAT_M (0.2 mm) is a tenth of the ICT mouth patch's median
edge length (2.2 mm); that patch's rest skin still has pairs closer than it, where the lips
touch and overlap and at the mouth corners, so it has to be opened first.

Derivatives. With g = dE_c/dx and H = d^2E_c/dx^2 on the skin's vertex coordinates,

    dE_c/du = B^T g,   d^2E_c/du^2 = B^T H B

(B does not depend on u). The obstacles are fixed within a solve: their gradient and Hessian
blocks are dropped (``vertex_hessian`` returns the whole H for a pose derivative). The
barrier is C^2 in the positions (b, b', b'' vanish at d = dhat), so pairs entering or
leaving the active set keep the energy twice differentiable.

One MPI rank: B has a column per dof (skin_sampling.SamplingOperator.global_matrix on one
rank). The module does no communication.

Reproducibility: ipctk's parallel loops (TBB) sum the pairs' terms in an order that varies
from run to run, so a solve's last digits (and its Newton path) did too; a SurfaceContact
sets ipctk to one thread (``ipctk.set_num_threads(1)``, for the whole process), which makes
every evaluation the same sum in the same order.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import ipctk
import numpy as np
import scipy.sparse

from ..errors import InputError

__all__ = ["Obstacle", "SurfaceContact", "barrier_stiffness", "DEFAULT_DHAT_M", "DEFAULT_KAPPA_SCALE"]

#: Default barrier activation distance (m): the gap held between surfaces in contact.
DEFAULT_DHAT_M = 2e-4
#: Default kappa / E (module docstring: why).
DEFAULT_KAPPA_SCALE = 1.0
#: Hessian projections: none, or each pair's local Hessian made PSD by clamping or by taking
#: the absolute value of its negative eigenvalues (ipctk.PSDProjectionMethod).
PROJECTIONS = {"none": ipctk.PSDProjectionMethod.NONE, "clamp": ipctk.PSDProjectionMethod.CLAMP,
               "abs": ipctk.PSDProjectionMethod.ABS}
#: The additive CCD's conservative rescaling: it stops a pair at (1 - this) of its distance.
CCD_RESCALING = 0.9


def barrier_stiffness(youngs_modulus_pa: float, scale: float = DEFAULT_KAPPA_SCALE) -> float:
    """The barrier stiffness kappa (Pa) for flesh of Young's modulus E: ``scale * E``.

    Parameters
    ----------
    youngs_modulus_pa : float
        Young's modulus of the flesh (Pa), e.g. the mean over the tets.
    scale : float
        kappa / E (module docstring: the contact pressure it gives at which gap).

    Returns
    -------
    float
        kappa (Pa).

    Raises
    ------
    InputError
        When E or the scale is not a positive finite number.
    """
    for name, value in (("youngs_modulus_pa", youngs_modulus_pa), ("scale", scale)):
        if not (np.isfinite(value) and value > 0):
            raise InputError(f"barrier_stiffness {name}", f"must be a positive number, got {value!r}")
    return float(scale * youngs_modulus_pa)


@dataclass
class Obstacle:
    """A rigid triangle surface (teeth): rest vertices (m), triangles, and its current pose.

    ``rotation`` (3, 3) and ``translation`` (3,) m place it at ``vertices @ rotation.T +
    translation``; the identity pose by default.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    name: str = "obstacle"
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def positions(self) -> np.ndarray:
        """Vertex positions (n, 3), m, at the current pose."""
        return np.asarray(self.vertices) @ np.asarray(self.rotation).T + np.asarray(self.translation)


def _checked_surface(vertices: np.ndarray, triangles: np.ndarray, source: str) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (n, 3) float64, triangles (m, 3) int32), or InputError naming ``source``."""
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(triangles)
    if V.ndim != 2 or V.shape[1] != 3 or not np.all(np.isfinite(V)):
        raise InputError(source, f"vertices must be a finite (n, 3) array, got shape {V.shape}")
    if F.ndim != 2 or F.shape[1] != 3 or len(F) == 0 or not np.issubdtype(F.dtype, np.integer):
        raise InputError(source, f"triangles must be a non-empty (m, 3) integer array, got shape {F.shape}")
    if F.min() < 0 or F.max() >= len(V):
        raise InputError(source, f"triangles index vertices outside 0..{len(V) - 1}")
    return V, F.astype(np.int32)


class SurfaceContact:
    """Barrier contact of an embedded skin (self-contact) and rigid obstacles.

    Parameters
    ----------
    skin_rest : (n_skin, 3) array
        Skin vertices at rest X (m).
    skin_triangles : (m, 3) int array
        Skin triangles (indices into ``skin_rest``).
    embedding : scipy.sparse matrix (3 n_skin, n_dofs)
        B: skin displacements B u (vertex-major) from the dof array u.
    dhat_m : float
        Barrier activation distance (m).
    kappa_pa : float
        Barrier stiffness (Pa; ``barrier_stiffness``).
    obstacles : sequence of Obstacle
        Rigid surfaces the skin must stay out of; they never collide with each other.

    Raises
    ------
    InputError
        When a surface, the embedding's shape, dhat or kappa cannot be used.
    """

    def __init__(self, skin_rest: np.ndarray, skin_triangles: np.ndarray, embedding: scipy.sparse.spmatrix,
                 *, dhat_m: float = DEFAULT_DHAT_M, kappa_pa: float, obstacles: Sequence[Obstacle] = ()):
        X, F = _checked_surface(skin_rest, skin_triangles, "contact skin")
        B = scipy.sparse.csr_matrix(embedding, dtype=np.float64)
        if B.shape[0] != 3 * len(X):
            raise InputError("contact embedding", f"has {B.shape[0]} rows, the skin needs 3 x {len(X)}")
        for name, value in (("dhat_m", dhat_m), ("kappa_pa", kappa_pa)):
            if not (np.isfinite(value) and value > 0):
                raise InputError(f"contact {name}", f"must be a positive number, got {value!r}")
        self.skin_rest, self.skin_triangles, self.embedding = X, F, B
        self.num_skin, self.num_dofs = len(X), B.shape[1]
        self.dhat_m, self.kappa_pa = float(dhat_m), float(kappa_pa)
        self.obstacles = list(obstacles)
        ipctk.set_num_threads(1)             # the same sums in the same order (module docstring)
        self.mesh = self._collision_mesh()
        #: The rest skin's mean edge length (m), the range of the cheap proximity bound
        #: before a CCD (``collision_free_fraction``).
        edges = ipctk.edges(np.asfortranarray(F.astype(np.int32)))
        self.mean_edge_m = float(np.mean(np.linalg.norm(X[edges[:, 0]] - X[edges[:, 1]], axis=1)))
        #: The longest move (m) of a vertex in one ``collision_free_step``: twice the mean edge.
        self.max_move_m = 2.0 * self.mean_edge_m
        self.potential = ipctk.BarrierPotential(self.dhat_m, self.kappa_pa, use_physical_barrier=True)
        #: How far (m) a vertex may move from where the broad phase last ran before it runs
        #: again (``_pairs_within``): dhat.
        self.broad_phase_margin_m = self.dhat_m
        self._cache = (None, None)          # (collision-mesh vertices, their NormalCollisions)
        self._broad = (None, None)          # (the vertices the broad phase ran at, its ipctk.Candidates)
        #: Broad phases run for the active set (``_pairs_within``), over this contact's life.
        self.broad_phase_runs = 0

    def _collision_mesh(self) -> ipctk.CollisionMesh:
        """The skin and the obstacles as one ipctk mesh (skin vertices first), with
        obstacle-obstacle pairs filtered out."""
        parts, faces, offset = [self.skin_rest], [self.skin_triangles], self.num_skin
        for ob in self.obstacles:
            V, T = _checked_surface(ob.vertices, ob.triangles, f"contact obstacle {ob.name!r}")
            parts.append(V @ np.asarray(ob.rotation).T + ob.translation)
            faces.append(T + offset)
            offset += len(V)
        rest = np.asfortranarray(np.vstack(parts))
        F = np.asfortranarray(np.vstack(faces).astype(np.int32))
        mesh = ipctk.CollisionMesh(rest, ipctk.edges(F), F)
        if self.obstacles:
            mesh.can_collide = ipctk.make_static_obstacle_filter(self.num_skin)
        return mesh

    # ----- positions -----
    def skin_positions(self, u: np.ndarray) -> np.ndarray:
        """Skin vertex positions X + B u (n_skin, 3), m."""
        return self.skin_rest + (self.embedding @ np.asarray(u, dtype=np.float64)).reshape(-1, 3)

    def set_obstacle_pose(self, index: int, rotation: np.ndarray, translation: np.ndarray) -> None:
        """Place obstacle ``index`` at ``rotation`` (3, 3), ``translation`` (3,) m."""
        R, t = np.asarray(rotation, dtype=np.float64), np.asarray(translation, dtype=np.float64)
        if R.shape != (3, 3) or t.shape != (3,) or not np.allclose(R.T @ R, np.eye(3), atol=1e-9):
            raise InputError(f"contact obstacle {self.obstacles[index].name!r}",
                             "pose must be a rotation matrix (3, 3) and a translation (3,)")
        self.obstacles[index].rotation, self.obstacles[index].translation = R, t
        self.restart()

    def restart(self) -> None:
        """Forget the last broad phase and active set: the next query runs the broad phase
        where it is asked. A solve calls it first (``quasi_static.Equilibrium``), so its
        contact sums depend on its own iterates only, not on the solves before it
        (``_pairs_within``: the broad phase's point orders the pairs, and so the round-off)."""
        self._cache = (None, None)
        self._broad = (None, None)

    def vertices(self, u: np.ndarray) -> np.ndarray:
        """All collision-mesh vertices (skin at u, then the obstacles at their poses), m."""
        parts = [self.skin_positions(u)] + [ob.positions() for ob in self.obstacles]
        return np.asfortranarray(np.vstack(parts))

    def _collisions(self, V: np.ndarray) -> ipctk.NormalCollisions:
        """The active pairs (closer than dhat) at vertices V; the last set is reused."""
        cached_V, cached = self._cache
        if cached_V is not None and np.array_equal(cached_V, V):
            return cached
        collisions = self._pairs_within(V, self.dhat_m, refresh=True)
        self._cache = (V.copy(), collisions)
        return collisions

    def _pairs_within(self, V: np.ndarray, distance: float, *, refresh: bool = False) -> ipctk.NormalCollisions:
        """The primitive pairs closer than ``distance`` (m) at vertices V, area-weighted.

        The broad phase (ipctk's candidates, most of the cost: about 15 ms on the ICT mouth
        against 1-3 ms for the distances of its candidates) is kept and reused: run at
        vertices W with boxes inflated by dhat / 2 + margin, it holds every pair closer
        than dhat + 2 margin at W. When no vertex of V is farther than m from W, a pair's
        distance at V is at least its distance at W less 2 m, so with ``distance`` + 2 m <=
        dhat + 2 margin the kept candidates hold every pair closer than ``distance`` at V.
        The set of pairs is the same as a fresh broad phase's; their order (and so the
        sums' last bits) is the candidates'. ``refresh``:
        run the broad phase again at V when the kept one does not cover V (else a one-off
        broad phase for this query).
        """
        V = np.asfortranarray(V, dtype=np.float64)
        pairs = ipctk.NormalCollisions()
        pairs.use_area_weighting = True
        W, candidates = self._broad
        move = np.inf if W is None else float(np.sqrt(np.max(np.sum((V - W) ** 2, axis=1), initial=0.0)))
        if distance + 2.0 * move > self.dhat_m + 2.0 * self.broad_phase_margin_m:
            if not refresh:
                pairs.build(self.mesh, V, distance)
                return pairs
            candidates = ipctk.Candidates()
            candidates.build(self.mesh, V, 0.5 * self.dhat_m + self.broad_phase_margin_m)
            self._broad = (V.copy(), candidates)
            self.broad_phase_runs += 1
        pairs.build(candidates, self.mesh, V, distance)
        return pairs

    # ----- energy and derivatives -----
    def energy(self, u: np.ndarray) -> float:
        """The contact energy E_c(u) (J). It grows without bound as a pair closes, but a
        state past a crossing (a surface through another) can have any value: the energy
        does not see it, so iterates must keep to ``collision_free_step`` from an
        intersection-free start."""
        V = self.vertices(u)
        return float(self.potential(self._collisions(V), self.mesh, V))

    def num_active(self, u: np.ndarray) -> int:
        """The number of primitive pairs closer than dhat at u."""
        return len(self._collisions(self.vertices(u)))

    def gradient(self, u: np.ndarray) -> np.ndarray:
        """dE_c/du = B^T g (N), a dof array."""
        V = self.vertices(u)
        g = self.potential.gradient(self._collisions(V), self.mesh, V)
        return self.embedding.T @ g[: 3 * self.num_skin]

    def vertex_hessian(self, u: np.ndarray, projection: str = "none") -> scipy.sparse.csc_matrix:
        """H = d^2E_c/dx^2 (N/m) on all collision-mesh coordinates (skin first, vertex-major),
        obstacle blocks included (for derivatives with respect to an obstacle's pose)."""
        if projection not in PROJECTIONS:
            raise InputError("contact projection", f"must be one of {sorted(PROJECTIONS)}, got {projection!r}")
        V = self.vertices(u)
        return self.potential.hessian(self._collisions(V), self.mesh, V, PROJECTIONS[projection])

    def hessian(self, u: np.ndarray, projection: str = "none") -> scipy.sparse.csr_matrix:
        """d^2E_c/du^2 = B^T H B (N/m), sparse (n_dofs, n_dofs).

        Parameters
        ----------
        u : (n_dofs,) array
            Displacement dofs (m).
        projection : {"none", "clamp", "abs"}
            "none": the exact Hessian (Taylor-exact; what the adjoint needs); "clamp" or
            "abs": each pair's local Hessian projected to PSD first, so the sum is PSD (a
            descent direction for Newton far from the solution).

        Returns
        -------
        scipy.sparse.csr_matrix
            The Hessian on the dofs.
        """
        n = 3 * self.num_skin
        H = self.vertex_hessian(u, projection).tocsr()[:n, :n]
        B = self.embedding
        return (B.T @ H @ B).tocsr()

    # ----- geometry queries -----
    def minimum_distance(self, u: np.ndarray) -> float:
        """The smallest distance (m) of the active pairs at u; inf when none is closer than dhat."""
        V = self.vertices(u)
        # ipctk returns the squared distance
        return float(np.sqrt(self._collisions(V).compute_minimum_distance(self.mesh, V)))

    def rest_collisions(self) -> int:
        """The number of pairs closer than dhat at u = 0 (should be 0: module docstring)."""
        return self.num_active(np.zeros(self.num_dofs))

    def has_intersections(self, u: np.ndarray) -> bool:
        """True when an edge of the collision mesh crosses a triangle at u (skin through
        skin, or skin through an obstacle)."""
        return bool(ipctk.has_intersections(self.mesh, self.vertices(u)))

    def approaching_skin_vertices(self, V0: np.ndarray, V1: np.ndarray, gap_m: float) -> np.ndarray:
        """The skin vertices of the pairs that the straight motion from V0 to V1 (all
        collision-mesh vertices, as ``vertices`` gives them, m) presses together: a pair
        outside ``gap_m`` whose path comes within it (through it too), or one inside it that
        the motion brings closer (skin against skin or against an obstacle); sorted ids.

        A pair within the gap that the motion takes apart or slides at the same distance is
        not one (``playback.player``'s release of the control sites under skin contact)."""
        V0, V1 = np.asfortranarray(V0, dtype=np.float64), np.asfortranarray(V1, dtype=np.float64)
        reach = gap_m + float(np.linalg.norm(V1 - V0, axis=1).max(initial=0.0))
        pairs = ipctk.NormalCollisions()
        pairs.build(self.mesh, V0, reach)
        E, F = self.mesh.edges, self.mesh.faces
        found = []
        for i in range(len(pairs)):
            # pairs[i] refers into pairs: it goes before pairs does. Left to the frame's
            # teardown, ipctk 1.6.1 crashed (SIGSEGV) at the return in 6 of 9 runs of the
            # rig's performance, at one frame (docs/results.md, ninth session).
            pair = pairs[i]
            try:
                ids = np.asarray(pair.vertex_ids(E, F))
                ids = ids[ids >= 0]
                x0, x1 = V0[ids].reshape(-1), V1[ids].reshape(-1)
                d0 = pair.compute_distance(x0)             # squared distances (ipctk's), m^2
                if d0 < gap_m ** 2:                        # within the gap: pressed if it closes
                    pressed = pair.compute_distance(x1) < d0
                else:                                      # outside it: pressed if the path enters it
                    pressed = pair.ccd(x0, x1, min_distance=gap_m, narrow_phase_ccd=ipctk.AdditiveCCD())[0]
            finally:
                del pair
            if pressed:
                found.append(ids[ids < self.num_skin])
        return np.unique(np.concatenate(found)) if found else np.zeros(0, dtype=np.int64)

    def intersecting_pairs(self, u: np.ndarray) -> np.ndarray:
        """(k, 2) int array of (edge, face) pairs of the collision mesh that cross at u (edges
        and faces as in ``self.mesh``); empty when there is no intersection."""
        V = self.vertices(u)
        broad = ipctk.HashGrid()
        broad.can_vertices_collide = self.mesh.can_collide
        broad.build(V, self.mesh.edges, self.mesh.faces, 1e-6 * float(np.ptp(V, axis=0).max()))
        E, F, pairs = self.mesh.edges, self.mesh.faces, []
        for cand in broad.detect_edge_face_candidates():
            e, f = E[cand.edge_id], F[cand.face_id]
            if len(set(e) & set(f)):
                continue                     # sharing a vertex is adjacency, not intersection
            if ipctk.is_edge_intersecting_triangle(V[e[0]], V[e[1]], V[f[0]], V[f[1]], V[f[2]]):
                pairs.append((cand.edge_id, cand.face_id))
        return np.array(pairs, dtype=np.int64).reshape(-1, 2)

    def collision_free_step(self, u: np.ndarray, du: np.ndarray) -> float:
        """A step alpha in [0, 1] such that the straight path from x(u) to x(u + alpha du)
        crosses no surface and moves no vertex more than ``max_move_m``; 1 when the whole
        step is both. x(u) must be intersection-free.

        The length cap is a trust region of the solves the step serves: a Newton direction
        that moves a skin vertex further than a few edge lengths (far from a solution, when
        the tangent is nearly singular, directions of metres were seen) is not trusted
        beyond that anyway, and the CCD's cost grows with the length of the path it sweeps
        (docs/results.md, the lips scene's solves). The collision-free fraction of the
        capped path is ``collision_free_fraction``'s.
        """
        V0, V1 = self.vertices(u), self.vertices(np.asarray(u) + np.asarray(du))
        move = float(np.sqrt(np.max(np.sum((V1 - V0) ** 2, axis=1), initial=0.0)))
        cap = 1.0 if move <= self.max_move_m else self.max_move_m / move
        if cap < 1.0:
            V1 = V0 + cap * (V1 - V0)
        return cap * self.collision_free_fraction(V0, V1)

    def collision_free_fraction(self, V0: np.ndarray, V1: np.ndarray) -> float:
        """The fraction alpha in [0, 1] of the straight path of every collision-mesh vertex
        from V0 to V1 (m, ``vertices`` layout: skin, then the obstacles) that crosses no
        surface; 1 when the whole path is free. V0 must be intersection-free.

        The narrow phase is ipctk's additive CCD (Li et al. 2021), conservative by
        construction: the step stops where a pair has closed to a tenth of its distance at
        V0 (it returns 0.9 of the time of impact), so the next iterate keeps a positive gap.
        Tight-inclusion CCD, ipctk's default, takes seconds on flat sheets pressed face to
        face (parallel edge-edge pairs), a common case for lips; the additive one does not.

        Before it, a bound that gives the same answer without the CCD when the step is
        short: no vertex moves more than m, so no pair's distance falls by more than 2 m;
        a pair farther apart than 2 m / 0.9 at V0 keeps more than a tenth of its distance,
        which the CCD would not stop. When no pair is that close (a proximity query at V0,
        run only while 2 m / 0.9 is below the skin's mean edge length, where it stays
        cheap), the path is free and alpha is 1; the CCD of such a step, whose cost grows
        with the swept volume, is what it saves (most Newton steps near a solution).
        """
        V0, V1 = np.asfortranarray(V0, dtype=np.float64), np.asfortranarray(V1, dtype=np.float64)
        move = float(np.sqrt(np.max(np.sum((V1 - V0) ** 2, axis=1), initial=0.0)))
        if move == 0.0:
            return 1.0
        # (floored at a hundredth of an edge: a far smaller query radius drives ipctk's hash
        # grid to cells it cannot allocate; a larger radius only finds more pairs)
        reach = max(2.0 * move / CCD_RESCALING, 0.01 * self.mean_edge_m)
        if reach < self.mean_edge_m and len(self._pairs_within(V0, reach)) == 0:
            return 1.0
        return float(ipctk.compute_collision_free_stepsize(
            self.mesh, V0, V1, narrow_phase_ccd=ipctk.AdditiveCCD(conservative_rescaling=CCD_RESCALING)))
