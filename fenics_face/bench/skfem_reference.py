"""Independent scikit-fem / NumPy references: compressible Neo-Hookean P1 FEM, and the
linear-elastic P2 cantilever.

The only module of fenics-face that imports scikit-fem (the ``test`` extra); the tests
and the benchmarks (``fenics-face bench forward``, ``bench stability``) import it from here.

This module is deliberately independent of the project's FEniCSx code: it is
written from the formulas below, uses scikit-fem only for the mesh and the P1
basis-function gradients / element volumes, and performs all element
kinematics and the sparse assembly with vectorized NumPy.

Model (per tetrahedron ``e`` with Lamé parameters ``mu_e``, ``lam_e`` in Pa)::

    Psi(F) = mu/2 (I1 - 3) - mu log J + lam/2 (log J)^2
    I1 = tr(F^T F),  J = det F,  F = I + grad u
    P(F)   = mu (F - F^-T) + lam log(J) F^-T                      (1st Piola)
    dP[dF] = mu dF + (mu - lam log J) F^-T dF^T F^-T + lam tr(F^-1 dF) F^-T

    Pi(u)  = sum_e vol_e Psi(F_e)          (P1: grad u constant per element)
    R(u)   = dPi/du - f_ext,   K = dR/du

Global DOF ordering is node-major interleaved: ``dof = 3 * node + component``
in the caller's node numbering.

``skfem.autodiff`` is intentionally *not* used (its 3x3 ``det`` helper has a
sign error in scikit-fem 12.0.2); determinants and inverses are written out by
hand.

``linear_p2_cantilever_tip`` is scikit-fem's own linear elasticity with its P2 element: the
small-load limit the P2 flesh model must approach (tests/fem/test_model.py).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from skfem import (
    Basis,
    ElementTetP1,
    ElementTetP2,
    ElementVector,
    FacetBasis,
    Functional,
    LinearForm,
    MeshTet,
    asm,
    condense,
    solve,
)
from skfem.models.elasticity import lame_parameters, linear_elasticity

__all__ = [
    "NeoHookeanReference",
    "gmsh_box_mesh",
    "lame_from_young_poisson",
    "det3",
    "inv3",
    "d_minus_log1p",
    "linear_p2_cantilever_tip",
]


# --------------------------------------------------------------------------
# Small vectorized 3x3 helpers (hand-written, no skfem.autodiff)
# --------------------------------------------------------------------------
def det3(A: np.ndarray) -> np.ndarray:
    """Determinant of a stack of 3x3 matrices (cofactor rule).

    Parameters
    ----------
    A : numpy.ndarray
        Shape (..., 3, 3).

    Returns
    -------
    numpy.ndarray
        Shape (...).
    """
    return (
        A[..., 0, 0] * (A[..., 1, 1] * A[..., 2, 2] - A[..., 1, 2] * A[..., 2, 1])
        - A[..., 0, 1] * (A[..., 1, 0] * A[..., 2, 2] - A[..., 1, 2] * A[..., 2, 0])
        + A[..., 0, 2] * (A[..., 1, 0] * A[..., 2, 1] - A[..., 1, 1] * A[..., 2, 0])
    )


def inv3(A: np.ndarray, det: np.ndarray | None = None) -> np.ndarray:
    """Inverse of a stack of 3x3 matrices via the adjugate: ``A^-1 = adj(A) / det A``.

    Parameters
    ----------
    A : numpy.ndarray
        Shape (..., 3, 3).
    det : numpy.ndarray, optional
        ``det3(A)``, if already known.

    Returns
    -------
    numpy.ndarray
        Shape (..., 3, 3).
    """
    if det is None:
        det = det3(A)
    adj = np.empty_like(A)
    adj[..., 0, 0] = A[..., 1, 1] * A[..., 2, 2] - A[..., 1, 2] * A[..., 2, 1]
    adj[..., 0, 1] = A[..., 0, 2] * A[..., 2, 1] - A[..., 0, 1] * A[..., 2, 2]
    adj[..., 0, 2] = A[..., 0, 1] * A[..., 1, 2] - A[..., 0, 2] * A[..., 1, 1]
    adj[..., 1, 0] = A[..., 1, 2] * A[..., 2, 0] - A[..., 1, 0] * A[..., 2, 2]
    adj[..., 1, 1] = A[..., 0, 0] * A[..., 2, 2] - A[..., 0, 2] * A[..., 2, 0]
    adj[..., 1, 2] = A[..., 0, 2] * A[..., 1, 0] - A[..., 0, 0] * A[..., 1, 2]
    adj[..., 2, 0] = A[..., 1, 0] * A[..., 2, 1] - A[..., 1, 1] * A[..., 2, 0]
    adj[..., 2, 1] = A[..., 0, 1] * A[..., 2, 0] - A[..., 0, 0] * A[..., 2, 1]
    adj[..., 2, 2] = A[..., 0, 0] * A[..., 1, 1] - A[..., 0, 1] * A[..., 1, 0]
    return adj / det[..., None, None]


def d_minus_log1p(d: np.ndarray) -> np.ndarray:
    """Cancellation-free ``d - log1p(d)`` (>= 0 for d > -1).

    For |d| < 1e-2 the Taylor series ``sum_{k>=2} (-1)^k d^k / k``: truncating after k = 12
    leaves an error ~ |d|^13/13 relative to the leading term d^2/2, i.e. < 2 * 1e-22 / 13 --
    far below double precision. Otherwise the direct difference has no catastrophic
    cancellation (``d - log1p(d)`` is then >= ~5e-5 |d|).

    Parameters
    ----------
    d : numpy.ndarray
        J - 1 per element.

    Returns
    -------
    numpy.ndarray
        Of the shape of ``d``.
    """
    d = np.asarray(d, dtype=np.float64)
    out = np.empty_like(d)
    small = np.abs(d) < 1e-2
    ds = d[small]
    # Horner evaluation of d^2 * (1/2 - d/3 + d^2/4 - ... + d^10/12)
    series = np.zeros_like(ds)
    for k in range(12, 1, -1):
        series = series * ds + ((-1.0) ** k) / k
    out[small] = ds * ds * series
    dl = d[~small]
    out[~small] = dl - np.log1p(dl)
    return out


def lame_from_young_poisson(E: float, nu: float) -> tuple[float, float]:
    """Lamé parameters from Young's modulus and Poisson's ratio (independent of ``fenics_face.forms``).

    Parameters
    ----------
    E : float
        Young's modulus (Pa).
    nu : float
        Poisson's ratio.

    Returns
    -------
    mu, lam : float
        Pa.
    """
    mu = E / (2.0 * (1.0 + nu))
    lam = E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))
    return mu, lam


# --------------------------------------------------------------------------
# Mesh generation (gmsh), independent of the project's mesh code
# --------------------------------------------------------------------------
def gmsh_box_mesh(lx: float, ly: float, lz: float, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Tetrahedral mesh of the box [0,lx]x[0,ly]x[0,lz] generated by gmsh (OCC kernel).

    Calls ``gmsh.initialize()`` / ``gmsh.finalize()`` itself, so it must not be called while
    another gmsh session is in use.

    Parameters
    ----------
    lx, ly, lz : float
        The box's edges (m).
    h : float
        The mesh size (m).

    Returns
    -------
    points : numpy.ndarray
        Shape (N, 3), float64, m.
    tets : numpy.ndarray
        Shape (T, 4), int64, numbered 0..N-1 over the nodes the tets use.
    """
    import gmsh

    gmsh.initialize()
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add("reference_box")
        gmsh.model.occ.addBox(0.0, 0.0, 0.0, lx, ly, lz)
        gmsh.model.occ.synchronize()
        gmsh.option.setNumber("Mesh.MeshSizeMin", h)
        gmsh.option.setNumber("Mesh.MeshSizeMax", h)
        gmsh.model.mesh.generate(3)

        node_tags, coords, _ = gmsh.model.mesh.getNodes()
        node_tags = np.asarray(node_tags, dtype=np.int64)
        coords = np.asarray(coords, dtype=np.float64).reshape(-1, 3)

        elem_types, _, elem_nodes = gmsh.model.mesh.getElements(dim=3)
        tet_blocks = [
            np.asarray(nodes, dtype=np.int64).reshape(-1, 4)
            for etype, nodes in zip(elem_types, elem_nodes)
            if etype == 4  # 4-node linear tetrahedron
        ]
        if not tet_blocks:
            raise RuntimeError("gmsh produced no linear tetrahedra")
        tet_tags = np.vstack(tet_blocks)
    finally:
        gmsh.finalize()

    # map gmsh node tag -> row of coords
    tag_to_row = np.full(node_tags.max() + 1, -1, dtype=np.int64)
    tag_to_row[node_tags] = np.arange(node_tags.size)
    tets_rows = tag_to_row[tet_tags]
    if np.any(tets_rows < 0):
        raise RuntimeError("gmsh tetrahedron references an unknown node tag")
    # keep only used nodes, contiguous numbering (sorted by original row)
    used, inverse = np.unique(tets_rows, return_inverse=True)
    points = coords[used].copy()
    tets = inverse.reshape(tets_rows.shape).astype(np.int64)
    return points, tets


# --------------------------------------------------------------------------
# Neo-Hookean reference
# --------------------------------------------------------------------------
class NeoHookeanReference:
    """Compressible Neo-Hookean P1 tetrahedral model (reference implementation).

    All vectors are length 3N with ``dof = 3 * node + component``; all returned matrices use
    the same numbering, regardless of tet orientation.

    Parameters
    ----------
    points : numpy.ndarray
        Node coordinates (m), shape (N, 3).
    tets : numpy.ndarray
        Tetrahedra in the caller's node numbering, shape (T, 4).
    mu, lam : numpy.ndarray or float
        Per-tet Lamé parameters (Pa), shape (T,) or scalars.

    Raises
    ------
    ValueError
        Badly shaped arrays, indices outside the nodes, or degenerate tets.
    """

    def __init__(self, points: np.ndarray, tets: np.ndarray, mu: np.ndarray, lam: np.ndarray):
        points = np.ascontiguousarray(points, dtype=np.float64)
        tets = np.array(tets, dtype=np.int64, copy=True)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points must have shape (N, 3), got {points.shape}")
        if tets.ndim != 2 or tets.shape[1] != 4:
            raise ValueError(f"tets must have shape (T, 4), got {tets.shape}")
        if tets.min() < 0 or tets.max() >= points.shape[0]:
            raise ValueError("tets reference nodes outside 0..N-1")

        n_tets = tets.shape[0]
        self.mu = np.broadcast_to(np.asarray(mu, dtype=np.float64), (n_tets,)).copy()
        self.lam = np.broadcast_to(np.asarray(lam, dtype=np.float64), (n_tets,)).copy()

        # Orient all tets positively (swap local nodes 2 and 3 where needed).
        # This only permutes local node order, so every element quantity is
        # unchanged; it keeps skfem's mapping conventions happy.
        X = points[tets]
        signed6 = det3(np.stack([X[:, 1] - X[:, 0], X[:, 2] - X[:, 0], X[:, 3] - X[:, 0]], axis=-1))
        if np.any(np.abs(signed6) <= 1e-14 * np.abs(X).max() ** 3):
            raise ValueError("mesh contains degenerate (zero-volume) tetrahedra")
        neg = signed6 < 0
        tets[neg, 2], tets[neg, 3] = tets[neg, 3].copy(), tets[neg, 2].copy()

        self.points = points
        self.tets = tets
        self.n_nodes = points.shape[0]
        self.n_tets = n_tets
        self.n_dofs = 3 * self.n_nodes

        # skfem: mesh in the caller's node numbering (MeshTet does not reorder
        # nodes with sort_t=False), scalar P1 basis with a 1-point rule
        # (gradients are constant, so one point is exact for everything here).
        self.mesh = MeshTet(points.T.copy(), tets.T.copy(), sort_t=False)
        basis = Basis(self.mesh, ElementTetP1(), intorder=1)
        # grads[e, a, j] = d phi_a / d X_j on element e (local node a)
        self.grads = np.stack([basis.basis[a][0].grad[:, :, 0].T for a in range(4)], axis=1)
        self.vol = basis.dx.sum(axis=1)  # |det A| / 6

        # element dofs (T, 12), ordered (local node a, component i) -> 3a + i
        self.elem_dofs = (3 * tets[:, :, None] + np.arange(3)[None, None, :]).reshape(n_tets, 12)
        self._init_sparsity()

    # ------------------------------------------------------------------ setup
    def _init_sparsity(self) -> None:
        """Precompute the CSR pattern of K and a scatter map element entries -> CSR data."""
        n = self.n_dofs
        rows = np.repeat(self.elem_dofs, 12, axis=1).ravel()
        cols = np.tile(self.elem_dofs, (1, 12)).ravel()
        keys = rows * n + cols
        unique_keys, self._k_scatter = np.unique(keys, return_inverse=True)
        self._k_indices = (unique_keys % n).astype(np.int64)
        row_of = unique_keys // n
        self._k_indptr = np.concatenate([[0], np.cumsum(np.bincount(row_of, minlength=n))]).astype(np.int64)
        self._k_nnz = unique_keys.size

        # material-sensitivity pattern: column e has the 12 dofs of element e
        order = np.argsort(self.elem_dofs, axis=1)
        self._s_rows = np.take_along_axis(self.elem_dofs, order, axis=1)
        self._s_order = order

    # ------------------------------------------------------------ kinematics
    def _check_u(self, u: np.ndarray) -> np.ndarray:
        u = np.asarray(u, dtype=np.float64)
        if u.shape != (self.n_dofs,):
            raise ValueError(f"u must have shape ({self.n_dofs},), got {u.shape}")
        return u

    def displacement_gradient(self, u: np.ndarray) -> np.ndarray:
        """H_e = grad u on each element: H[e,i,j] = sum_a u[3 n_a + i] dphi_a/dX_j.

        Parameters
        ----------
        u : numpy.ndarray
            Displacement (m), length 3N.

        Returns
        -------
        numpy.ndarray
            Shape (T, 3, 3).
        """
        u = self._check_u(u)
        ue = u.reshape(-1, 3)[self.tets]  # (T, 4, 3)
        return np.einsum("eai,eaj->eij", ue, self.grads)

    def _kinematics(self, u: np.ndarray, *, require_positive_J: bool = True) -> dict:
        """Cancellation-free element kinematics.

        With H = grad u and F = I + H, the exact expansion
            det(I + H) = 1 + tr H + 1/2((tr H)^2 - tr(H^2)) + det H
        gives d = J - 1 without forming J (no O(1) cancellation), and
        log J = log1p(d).
        """
        H = self.displacement_gradient(u)
        trH = np.einsum("eii->e", H)
        trH2 = np.einsum("eij,eji->e", H, H)  # tr(H H)
        second_inv = 0.5 * (trH * trH - trH2)  # I2(H)
        detH = det3(H)
        d = trH + second_inv + detH  # J - 1
        if np.any(~np.isfinite(d)):
            raise ValueError("non-finite displacement gradient")
        if require_positive_J and np.any(d <= -1.0):
            raise ValueError(f"deformation inverts {np.count_nonzero(d <= -1.0)} element(s) (J <= 0)")
        F = H + np.eye(3)
        J = 1.0 + d
        Finv = inv3(F, J)
        FinvT = np.transpose(Finv, (0, 2, 1))
        logJ = np.log1p(d)
        return dict(H=H, F=F, d=d, J=J, logJ=logJ, Finv=Finv, FinvT=FinvT,
                    trH=trH, trH2=trH2, second_inv=second_inv, detH=detH)

    def _f_minus_finvT(self, kin: dict) -> np.ndarray:
        """F - F^-T computed without O(1) cancellation.

        F^-T (F^T F - I) = F^-T F^T F - F^-T = F - F^-T, and
        F^T F - I = H + H^T + H^T H contains no subtraction of O(1) numbers,
        so the product is accurate relative to |H| even for tiny strains.
        """
        H = kin["H"]
        E2 = H + np.transpose(H, (0, 2, 1)) + np.einsum("eki,ekj->eij", H, H)  # F^T F - I
        return np.einsum("eik,ekj->eij", kin["FinvT"], E2)

    def _psi_parts(self, kin: dict) -> tuple[np.ndarray, np.ndarray]:
        """Return (A, B) with Psi = mu/2 A + lam/2 B, both cancellation-free.

        A = I1 - 3 - 2 log J. Since I1 - 3 = tr(F^T F) - 3 = 2 tr H + |H|_F^2 and
        tr H = d - I2(H) - det H,
            A = |H|_F^2 + 2 (tr H - d) + 2 (d - log1p d)
              = |H|_F^2 - ((tr H)^2 - tr(H^2)) - 2 det H + 2 (d - log1p d),
        every term being O(|H|^2) and computed to full relative accuracy.
        B = (log J)^2.
        """
        H = kin["H"]
        normH2 = np.einsum("eij,eij->e", H, H)
        A = normH2 - 2.0 * kin["second_inv"] - 2.0 * kin["detH"] + 2.0 * d_minus_log1p(kin["d"])
        B = kin["logJ"] ** 2
        return A, B

    def _stress(self, kin: dict) -> np.ndarray:
        """First Piola stress P = mu (F - F^-T) + lam log(J) F^-T, shape (T, 3, 3)."""
        return (self.mu[:, None, None] * self._f_minus_finvT(kin)
                + (self.lam * kin["logJ"])[:, None, None] * kin["FinvT"])

    def _scatter_vector(self, elem_vec: np.ndarray) -> np.ndarray:
        """Assemble element vectors (T, 4, 3) into a global vector of length 3N."""
        return np.bincount(self.elem_dofs.ravel(), weights=elem_vec.reshape(-1), minlength=self.n_dofs)

    # ---------------------------------------------------------------- public
    def element_energy_density(self, u: np.ndarray) -> np.ndarray:
        """Psi(F_e) for each element (J/m^3).

        Parameters
        ----------
        u : numpy.ndarray
            Displacement (m), length 3N.

        Returns
        -------
        numpy.ndarray
            Shape (T,).
        """
        kin = self._kinematics(u)
        A, B = self._psi_parts(kin)
        return 0.5 * self.mu * A + 0.5 * self.lam * B

    def energy(self, u: np.ndarray) -> float:
        """Total internal energy Pi(u) = sum_e vol_e Psi(F_e) (J).

        Parameters
        ----------
        u : numpy.ndarray
            Displacement (m), length 3N.

        Returns
        -------
        float
        """
        return float(np.dot(self.vol, self.element_energy_density(u)))

    def internal_force(self, u: np.ndarray) -> np.ndarray:
        """dPi/du (N): f[3 n_a + i] += vol_e sum_j P_ij dphi_a/dX_j.

        Parameters
        ----------
        u : numpy.ndarray
            Displacement (m), length 3N.

        Returns
        -------
        numpy.ndarray
            Length 3N.
        """
        kin = self._kinematics(u)
        P = self._stress(kin)
        fe = self.vol[:, None, None] * np.einsum("eij,eaj->eai", P, self.grads)
        return self._scatter_vector(fe)

    def residual(self, u: np.ndarray, forces: np.ndarray) -> np.ndarray:
        """R(u) = dPi/du - f_ext (N).

        Parameters
        ----------
        u : numpy.ndarray
            Displacement (m), length 3N.
        forces : numpy.ndarray
            External nodal forces (N), length 3N.

        Returns
        -------
        numpy.ndarray
            Length 3N.
        """
        return self.internal_force(u) - np.asarray(forces, dtype=np.float64)

    def element_tangents(self, u: np.ndarray) -> np.ndarray:
        """Element stiffness blocks Ke[e, a, i, b, k] = d f_(a,i) / d u_(b,k).

        With dP_ij = A_ijkl dF_kl and (from the linearization formula)
            A_ijkl = mu d_ik d_jl + (mu - lam log J) Finv_li Finv_jk + lam Finv_ji Finv_lk,
        contracting with G_a = grad phi_a (dF = u_b (x) G_b) and writing the spatial gradients
        c_a = F^-T G_a gives
            Ke[a,i,b,k] = vol [ mu d_ik (G_a . G_b)
                                + (mu - lam log J) c_b,i c_a,k
                                + lam c_a,i c_b,k ].

        Parameters
        ----------
        u : numpy.ndarray
            Displacement (m), length 3N.

        Returns
        -------
        numpy.ndarray
            Shape (T, 4, 3, 4, 3), N/m.
        """
        kin = self._kinematics(u)
        G = self.grads
        c = np.einsum("eij,eaj->eai", kin["FinvT"], G)  # (T, 4, 3)
        GG = np.einsum("eaj,ebj->eab", G, G)
        coef_mu = self.mu * self.vol
        coef_geo = (self.mu - self.lam * kin["logJ"]) * self.vol
        coef_lam = self.lam * self.vol
        Ke = np.einsum("e,eab,ik->eaibk", coef_mu, GG, np.eye(3))
        Ke += coef_geo[:, None, None, None, None] * np.einsum("ebi,eak->eaibk", c, c)
        Ke += coef_lam[:, None, None, None, None] * np.einsum("eai,ebk->eaibk", c, c)
        return Ke

    def tangent(self, u: np.ndarray) -> sp.csr_matrix:
        """Tangent K = dR/du (N/m).

        Parameters
        ----------
        u : numpy.ndarray
            Displacement (m), length 3N.

        Returns
        -------
        scipy.sparse.csr_matrix
            3N x 3N.
        """
        Ke = self.element_tangents(u).reshape(self.n_tets, 144)
        data = np.bincount(self._k_scatter, weights=Ke.ravel(), minlength=self._k_nnz)
        return sp.csr_matrix((data, self._k_indices.copy(), self._k_indptr.copy()),
                             shape=(self.n_dofs, self.n_dofs))

    def material_sensitivities(self, u: np.ndarray) -> tuple[sp.csr_matrix, sp.csr_matrix]:
        """dR/dmu and dR/dlam.

        R is linear in (mu_e, lam_e):
            dR/dmu_e  = vol_e (F - F^-T) : grad phi    (12 entries, element e's dofs)
            dR/dlam_e = vol_e log(J) F^-T : grad phi

        Parameters
        ----------
        u : numpy.ndarray
            Displacement (m), length 3N.

        Returns
        -------
        dR_dmu, dR_dlam : scipy.sparse.csr_matrix
            3N x T each (N/Pa).
        """
        kin = self._kinematics(u)
        G = self.grads
        dmu = self.vol[:, None, None] * np.einsum("eij,eaj->eai", self._f_minus_finvT(kin), G)
        dlam = (self.vol * kin["logJ"])[:, None, None] * np.einsum("eij,eaj->eai", kin["FinvT"], G)
        indptr = np.arange(0, 12 * self.n_tets + 1, 12)
        shape = (self.n_dofs, self.n_tets)

        def as_csr(ev: np.ndarray) -> sp.csr_matrix:
            vals = np.take_along_axis(ev.reshape(self.n_tets, 12), self._s_order, axis=1)
            csc = sp.csc_matrix((vals.ravel(), self._s_rows.ravel(), indptr), shape=shape)
            return csc.tocsr()

        return as_csr(dmu), as_csr(dlam)

    def linear_elastic_stiffness(self) -> sp.csr_matrix:
        """Small-strain stiffness with the same Lamé parameters (equals tangent(0)).

        Returns
        -------
        scipy.sparse.csr_matrix
            3N x 3N (N/m).
        """
        return self.tangent(np.zeros(self.n_dofs))

    # ----------------------------------------------------------------- solve
    def _energy_or_inf(self, u: np.ndarray, forces: np.ndarray) -> float:
        """Pi(u) - f.u, or +inf if u is non-finite or inverts an element."""
        if not np.all(np.isfinite(u)):
            return np.inf
        try:
            kin = self._kinematics(u)
        except ValueError:
            return np.inf
        A, B = self._psi_parts(kin)
        value = float(np.dot(self.vol, 0.5 * self.mu * A + 0.5 * self.lam * B)) - float(np.dot(forces, u))
        return value if np.isfinite(value) else np.inf

    def _solve_inputs(self, fixed_dofs, fixed_values, forces, u0):
        """The solve's arrays checked: (forces, fixed dofs, their values, free dofs, start u)."""
        n = self.n_dofs
        forces = np.asarray(forces, dtype=np.float64)
        if forces.shape != (n,):
            raise ValueError(f"forces must have shape ({n},), got {forces.shape}")
        fixed_dofs = np.asarray(fixed_dofs, dtype=np.int64).ravel()
        fixed_values = np.broadcast_to(np.asarray(fixed_values, dtype=np.float64), fixed_dofs.shape).copy()
        if np.unique(fixed_dofs).size != fixed_dofs.size:
            raise ValueError("fixed_dofs contains duplicates")
        is_fixed = np.zeros(n, dtype=bool)
        is_fixed[fixed_dofs] = True
        free = np.flatnonzero(~is_fixed)

        u = np.zeros(n) if u0 is None else np.array(u0, dtype=np.float64, copy=True)
        if u.shape != (n,) or not np.all(np.isfinite(u)):
            raise ValueError("u0 must be a finite vector of length 3N")
        return forces, fixed_dofs, fixed_values, free, u

    def _newton_step(self, u, R, free, fixed_dofs, du_c, dirichlet_pending, iteration, ref):
        """The Newton direction (free part solved, fixed part the Dirichlet increment) and
        the updated reference norm (the first lifting counts in it)."""
        K = self.tangent(u)
        rhs = -R[free]
        if dirichlet_pending:
            lift = K[free][:, fixed_dofs] @ du_c
            if iteration == 1:
                ref = max(ref, float(np.linalg.norm(lift)))
            rhs = rhs - lift
        K_ff = K[free][:, free].tocsc()
        try:
            # K is symmetric: SuperLU in symmetric mode with a minimum-degree
            # ordering of K + K^T (pivoting still allowed for indefinite K).
            lu = spla.splu(K_ff, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.1,
                           options=dict(SymmetricMode=True))
            du_f = lu.solve(rhs)
        except RuntimeError as exc:  # exactly singular factor
            raise RuntimeError(f"Newton iteration {iteration}: linear solve failed ({exc})") from exc
        if not np.all(np.isfinite(du_f)):
            raise RuntimeError(f"Newton iteration {iteration}: linear solve returned non-finite values "
                               "(singular tangent; is the body sufficiently constrained?)")
        du = np.zeros(self.n_dofs)
        du[free] = du_f
        if dirichlet_pending:
            du[fixed_dofs] = du_c
        return du, du_f, ref

    def _line_search(self, u, du, du_f, R, forces, free, last_residual, ref, dirichlet_pending, iteration):
        """Backtracking on the energy Pi(u) - f.u along ``du``: the accepted trial state."""
        e0 = self._energy_or_inf(u, forces)
        slope = float(np.dot(R[free], du_f))  # directional derivative (free part)
        scale = abs(e0) + abs(float(np.dot(forces, u))) + abs(slope)
        alpha = 1.0
        while True:
            u_trial = u + alpha * du
            e1 = self._energy_or_inf(u_trial, forces)
            if np.isfinite(e1):
                if dirichlet_pending or slope >= 0.0:
                    # boundary motion / non-descent direction: only require admissibility
                    # plus no blow-up of the residual
                    R_trial = self.internal_force(u_trial) - forces
                    if np.linalg.norm(R_trial[free]) <= max(10.0 * last_residual, ref) or alpha < 1e-3:
                        return u_trial
                elif e1 <= e0 + 1e-4 * alpha * slope + 1e-12 * scale:
                    # Armijo (with round-off slack: near convergence the energy
                    # decrease falls below double-precision resolution of Pi)
                    return u_trial
            alpha *= 0.5
            if alpha < 1e-10:
                raise RuntimeError(f"Newton iteration {iteration}: line search failed "
                                   f"(||R_free|| = {last_residual:.3e})")

    def solve(self, fixed_dofs: np.ndarray, fixed_values: np.ndarray, forces: np.ndarray, *,
              rtol: float = 1e-10, max_iterations: int = 50, u0: np.ndarray | None = None,
              ) -> tuple[np.ndarray, int, list[float]]:
        """Newton's method with backtracking line search on Pi(u) - f.u.

        Dirichlet dofs are eliminated. The Dirichlet increment (g - u_c) is applied inside
        the Newton step (linearized lifting, K_fc du_c moved to the right-hand side) so
        non-zero prescribed values do not have to be imposed abruptly. Converged when the
        Dirichlet values are attained and
        ||R_free|| <= rtol * max(||R_free(u0)||, ||f||, ||K_fc (g - u0_c)||).

        Parameters
        ----------
        fixed_dofs : np.ndarray
            Dof indices (``3 * node + component``) held at ``fixed_values``; no duplicates.
        fixed_values : np.ndarray
            Their prescribed displacements (m), broadcast to ``fixed_dofs``' shape.
        forces : np.ndarray
            External nodal forces (N), shape (3N,).
        rtol : float
            Relative tolerance on the free residual norm.
        max_iterations : int
            Newton iteration cap.
        u0 : np.ndarray, optional
            Start displacement (m), shape (3N,); zero when omitted.

        Returns
        -------
        u : np.ndarray
            The equilibrium displacement (m), shape (3N,).
        iterations : int
            Newton steps taken.
        residual_history : list of float
            ``residual_history[k]`` is ||R_free|| (N) after k Newton steps.

        Raises
        ------
        ValueError
            Badly shaped or non-finite input, or duplicate fixed dofs.
        RuntimeError
            The start inverts an element, a linear solve or the line search fails, the
            residual is non-finite, or the iteration cap is reached.
        """
        forces, fixed_dofs, fixed_values, free, u = self._solve_inputs(fixed_dofs, fixed_values, forces, u0)
        try:
            R = self.internal_force(u) - forces
        except ValueError as exc:
            raise RuntimeError(f"initial guess is not admissible: {exc}") from exc

        ref = max(np.linalg.norm(R[free]), np.linalg.norm(forces))
        history = [float(np.linalg.norm(R[free]))]
        dir_tol = 1e-14 * max(1.0, np.abs(fixed_values).max(initial=0.0), np.abs(u).max(initial=0.0))

        for iteration in range(1, max_iterations + 1):
            du_c = fixed_values - u[fixed_dofs]
            dirichlet_pending = np.abs(du_c).max(initial=0.0) > dir_tol
            if not dirichlet_pending and history[-1] <= rtol * (ref if ref > 0.0 else 1.0):
                # (ref == 0: unloaded homogeneous problem, absolute tolerance rtol)
                return u, iteration - 1, history
            du, du_f, ref = self._newton_step(u, R, free, fixed_dofs, du_c, dirichlet_pending, iteration, ref)
            u = self._line_search(u, du, du_f, R, forces, free, history[-1], ref, dirichlet_pending, iteration)
            R = self.internal_force(u) - forces
            rnorm = float(np.linalg.norm(R[free]))
            if not np.isfinite(rnorm):
                raise RuntimeError(f"Newton iteration {iteration}: non-finite residual")
            history.append(rnorm)

        du_c = fixed_values - u[fixed_dofs]
        if np.abs(du_c).max(initial=0.0) <= dir_tol and history[-1] <= rtol * (ref if ref > 0.0 else 1.0):
            return u, max_iterations, history
        raise RuntimeError(f"Newton did not converge in {max_iterations} iterations: "
                           f"||R_free|| = {history[-1]:.3e}, target {rtol * ref:.3e}")


# --------------------------------------------------------------------------
# Linear-elastic P2 cantilever (scikit-fem's own P2 element and assembly)
# --------------------------------------------------------------------------


def linear_p2_cantilever_tip(extent: Sequence[Sequence[float]], cells: Sequence[int], load_n: float, E: float,
                             nu: float) -> float:
    """Mean tip deflection u_z (m) of a linear-elastic P2 cantilever (scikit-fem's ElementTetP2 and linear_elasticity).

    Parameters
    ----------
    extent : sequence
        The box ((x0, y0, z0), (x1, y1, z1)) (m).
    cells : sequence of int
        (nx, ny, nz) hexes of 6 tets each.
    load_n : float
        The total force (N) in z, spread uniformly over the tip face x = x1; the face
        x = x0 is clamped.
    E : float
        Young's modulus (Pa).
    nu : float
        Poisson's ratio.

    Returns
    -------
    float
        The mean u_z over the tip face (m).
    """
    (x0, y0, z0), (x1, y1, z1) = extent
    nx, ny, nz = cells
    m = MeshTet.init_tensor(np.linspace(x0, x1, nx + 1), np.linspace(y0, y1, ny + 1),
                            np.linspace(z0, z1, nz + 1))
    m = m.with_boundaries({"clamp": lambda x: x[0] < x0 + 1e-9, "tip": lambda x: x[0] > x1 - 1e-9})
    e = ElementVector(ElementTetP2())
    ib = Basis(m, e)
    K = asm(linear_elasticity(*lame_parameters(E, nu)), ib)
    fb = FacetBasis(m, e, facets=m.boundaries["tip"])
    area = (y1 - y0) * (z1 - z0)
    t = np.asarray(load_n, dtype=float) / area

    @LinearForm
    def load(v, w):
        return t[0] * v[0] + t[1] * v[1] + t[2] * v[2]

    u = solve(*condense(K, asm(load, fb), D=ib.get_dofs("clamp")))

    @Functional
    def uz(w):
        return w["u"][2]

    return float(uz.assemble(fb, u=fb.interpolate(u))) / area


