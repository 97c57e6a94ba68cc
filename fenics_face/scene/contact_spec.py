"""The scene's [contact]: which barrier contact the solves carry, and the rest skin's check.

Schema::

    [contact]
    self = true          # the skin against itself (lips against lips); default true
    teeth = true         # the skin against the teeth; default: whether the scene has [teeth]
    dhat_m = 0.0002      # barrier activation distance (m); default surface_contact.DEFAULT_DHAT_M
    kappa_scale = 1.0    # kappa / the flesh's Young's modulus; default surface_contact.DEFAULT_KAPPA_SCALE

The solves (fenics_face.fem.surface_contact) must start from a rest that carries no contact
force and crosses nothing: ``check_rest`` refuses a rest skin that passes through itself
(``self``) or has primitive pairs closer than dhat (skin-skin with ``self``, skin-teeth with
``teeth``), naming the key to change.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError

__all__ = ["Contact", "CONTACT_KEYS", "load_contact", "check_rest"]

#: [contact] keys -> kind
CONTACT_KEYS = {"self": "bool", "teeth": "bool", "dhat_m": "float", "kappa_scale": "float"}


@dataclass(frozen=True)
class Contact:
    """The scene's [contact] (fenics_face.fem.surface_contact builds it)."""

    self_contact: bool      # [contact] self: the skin against itself (lips against lips)
    teeth: bool             # the skin against the teeth ([teeth] needed)
    dhat_m: float           # barrier activation distance (m)
    kappa_scale: float      # kappa / the flesh's Young's modulus (surface_contact.barrier_stiffness)


def load_contact(raw: dict | None, where, *, has_teeth: bool) -> Contact | None:
    """The [contact] table read.

    Parameters
    ----------
    raw : dict or None
        The table's keys, of the kinds ``CONTACT_KEYS`` says (checked by the caller); None: no contact.
    where : callable
        ``where(key)`` names ``[contact] key`` of the scene file in errors.
    has_teeth : bool
        Whether the scene has [teeth].

    Returns
    -------
    Contact or None

    Raises
    ------
    InputError
        teeth = true without [teeth], both kinds off, a non-positive dhat_m or kappa_scale.
    """
    if raw is None:
        return None
    from ..fem.surface_contact import DEFAULT_DHAT_M, DEFAULT_KAPPA_SCALE

    contact = Contact(self_contact=raw.get("self", True), teeth=raw.get("teeth", has_teeth),
                      dhat_m=raw.get("dhat_m", DEFAULT_DHAT_M), kappa_scale=raw.get("kappa_scale", DEFAULT_KAPPA_SCALE))
    if contact.teeth and not has_teeth:
        raise InputError(where("teeth"), "is true but the scene has no [teeth] section")
    if not (contact.self_contact or contact.teeth):
        raise InputError(where("self"), "and teeth are both false: leave [contact] out instead")
    for key, value in (("dhat_m", contact.dhat_m), ("kappa_scale", contact.kappa_scale)):
        if not value > 0:
            raise InputError(where(key), f"must be positive, got {value!r}")
    return contact


def _close_pairs(V: np.ndarray, F: np.ndarray, patches: np.ndarray | None, dhat: float) -> tuple[int, float]:
    """(pairs closer than dhat, the closest distance m) of a surface; ``patches`` (per vertex)
    keeps only pairs between different patches."""
    import ipctk

    V = np.asfortranarray(V, dtype=np.float64)
    F = np.asfortranarray(F, dtype=np.int32)
    mesh = ipctk.CollisionMesh(V, ipctk.edges(F), F)
    if patches is not None:
        mesh.can_collide = ipctk.make_vertex_patches_filter(patches.astype(np.int32).reshape(-1, 1))
    collisions = ipctk.NormalCollisions()
    collisions.build(mesh, V, dhat)
    if len(collisions) == 0:
        return 0, float("inf")
    return len(collisions), float(np.sqrt(collisions.compute_minimum_distance(mesh, V)))


def _self_crossings(V: np.ndarray, F: np.ndarray) -> bool:
    import ipctk

    V = np.asfortranarray(V, dtype=np.float64)
    F = np.asfortranarray(F, dtype=np.int32)
    return bool(ipctk.has_intersections(ipctk.CollisionMesh(V, ipctk.edges(F), F), V))


def check_rest(contact: Contact, skin_vertices: np.ndarray, skin_triangles: np.ndarray, teeth, where) -> None:
    """Raise when the rest skin cannot start a contact solve.

    Parameters
    ----------
    contact : Contact
        What contact the solves carry.
    skin_vertices, skin_triangles : arrays
        The rest skin (m).
    teeth : Teeth or None
        The teeth rows at rest (with ``contact.teeth``).
    where : callable
        ``where(key)`` names ``[contact] key`` of the scene file in errors.

    Raises
    ------
    InputError
        The rest skin passes through itself ([contact] self), or has pairs closer than dhat
        (skin-skin or skin-teeth; [contact] dhat_m).
    """
    V, F = np.asarray(skin_vertices, dtype=np.float64), np.asarray(skin_triangles)
    dhat = contact.dhat_m
    if contact.self_contact:
        if _self_crossings(V, F):
            raise InputError(where("self"), "the rest skin passes through itself: a contact solve must start "
                                            "intersection-free (open the rest skin, or self = false)")
        k, d = _close_pairs(V, F, None, dhat)
        if k:
            raise InputError(where("dhat_m"), f"{k} pairs of the rest skin are closer than {1e3 * dhat:.3g} mm "
                                              f"(closest {1e3 * d:.3g} mm): the rest would carry contact forces; "
                                              f"use a smaller dhat_m or open the rest skin")
    if contact.teeth:
        rows = [(teeth.upper_vertices, teeth.upper_triangles), (teeth.lower_vertices, teeth.lower_triangles)]
        TV = np.vstack([V] + [v for v, _ in rows])
        offsets = np.cumsum([len(V)] + [len(v) for v, _ in rows])
        TF = np.vstack([F] + [t + o for (_, t), o in zip(rows, offsets[:-1])])
        patches = np.r_[np.zeros(len(V)), np.ones(len(TV) - len(V))]
        k, d = _close_pairs(TV, TF, patches, dhat)
        if k:
            raise InputError(where("dhat_m"), f"{k} skin-teeth pairs are closer than {1e3 * dhat:.3g} mm at rest "
                                              f"(closest {1e3 * d:.3g} mm): the rest would carry contact forces; "
                                              f"use a smaller dhat_m or move the teeth")
