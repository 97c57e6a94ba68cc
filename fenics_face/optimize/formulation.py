"""The formulation of the fit: one named, immutable value.

What the fit is, grouped by what each part is (each group validated where it is built):

* ``search`` (``ControlSearch``): how the control sites are found on the rest
  linearization (greedy group OMP or group lasso), the force threshold and the budgets;
* ``control`` (``SiteControl``): what a site is: a point force or a kernel load
  (``control_load``, ``control_radius_m``), pushed by a force or held at a displacement
  (``control_mode``), and the weight of a held kernel site's reaction;
* ``materials`` (``MaterialFit``): whether and how the per-tet materials are fitted
  (free log mu, log lambda or soft tissue: mu within a bound, nu in a range);
* ``barriers`` (``TetBarriers``): the crushed / torn tet barriers (weight 0: none);
* ``safeguards`` (``Safeguards``): what a trial point of LM must satisfy;
* ``fit`` (``FitSchedule``): the alternation (or joint fit), its gammas, their decay,
  the iteration counts and the stopping rule, and the targets' weights.

Two presets: ``SOUND`` (the default: held sites with kernel loads fitted jointly with
soft-tissue materials inside tet barriers, trial states stable with their sites held: the
shipped scenes' fit) and ``PAPER`` (the poster's formulation: point forces, free log mu
and log lambda, force and material LM alternating, nothing else). A scene's
``[optimization]`` names its preset (``formulation = "paper"``; default ``"sound"``) and
gives only what differs, in the flat keys below (each group's field names, e.g.
``gamma_f``, ``max_control_nodes``): ``formulation_of(table)``; ``Formulation.replace``
takes the same flat keys (``--quick``'s overrides).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from ..errors import InputError
from ..typed_values import is_number, typed
from .material_parameters import KINDS as MATERIAL_KINDS

SEARCHES = ("greedy", "group_lasso")
MODES = ("force", "displacement")
LOADS = ("point", "kernel")


def _number(name: str, value, ok: bool, why: str) -> None:
    """InputError(name) unless ``value`` is a finite number and ``ok``."""
    if not (is_number(value) and ok):
        raise InputError(name, f"{value!r} {why}")


def _integer(name: str, value, least: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < least:
        raise InputError(name, f"{value!r} must be an integer >= {least}")


def _optional(name: str, value, ok, why: str) -> None:
    if value is not None:
        _number(name, value, is_number(value) and ok(value), f"{why} or None")


def _choice(name: str, value, known: tuple, what: str) -> None:
    if value not in known:
        raise InputError(name, f"{value!r} is not a known {what} (known: {', '.join(repr(k) for k in known)})")


def _flag(name: str, value) -> None:
    if not isinstance(value, bool):
        raise InputError(name, f"{value!r} must be true or false")


@dataclass(frozen=True)
class ControlSearch:
    """Step 1: the control sites, from the rest linearization (fenics_face.optimize.optimizer).

    ``control_search``: "greedy" (group OMP, ``search_batch`` candidates a round, scores
    relative to each node's response norm when ``search_normalized``, ridge
    ``search_ridge`` in scaled units) or "group_lasso" (IRLS, gamma_s = ``sparsity`` x its
    zero-solution bound, ``sparsity_rounds`` rounds). The sites are the candidates whose
    force exceeds ``force_threshold_n`` (N), at most ``max_control_nodes`` per target
    (None: no cap), or that target's entry of ``max_control_nodes_by_target``
    ((name, cap) pairs).
    """

    control_search: str = "greedy"
    search_batch: int = 1
    search_normalized: bool = True
    search_ridge: float = 1e-3
    sparsity: float = 0.02
    sparsity_rounds: int = 6
    force_threshold_n: float = 0.01
    max_control_nodes: int | None = None
    max_control_nodes_by_target: tuple = ()

    def __post_init__(self):
        caps = self.max_control_nodes_by_target
        if isinstance(caps, dict):
            object.__setattr__(self, "max_control_nodes_by_target", tuple(caps.items()))
        _choice("control_search", self.control_search, SEARCHES, "search")
        _integer("search_batch", self.search_batch, 1)
        _flag("search_normalized", self.search_normalized)
        _number("search_ridge", self.search_ridge, self.search_ridge >= 0, "must be >= 0")
        _number("sparsity", self.sparsity, 0 <= self.sparsity < 1, "must lie in [0, 1)")
        _number("sparsity_rounds", self.sparsity_rounds, self.sparsity_rounds >= 1, "must be >= 1")
        _number("force_threshold_n", self.force_threshold_n, self.force_threshold_n > 0,
                "must be > 0 N (a zero threshold keeps every candidate)")
        if self.max_control_nodes is not None:
            _number("max_control_nodes", self.max_control_nodes, self.max_control_nodes >= 1, "must be >= 1")
        for name, cap in self.max_control_nodes_by_target:
            if isinstance(cap, bool) or not isinstance(cap, int) or cap < 1:
                raise InputError(f"max_control_nodes_by_target {name}", f"{cap!r} must be an integer >= 1")

    def budget(self, target: str) -> int | None:
        """The most control sites target ``target`` may have (None: no cap)."""
        return dict(self.max_control_nodes_by_target).get(target, self.max_control_nodes)


@dataclass(frozen=True)
class SiteControl:
    """What a control site is (fenics_face.optimize.control_loads, forward_maps).

    ``control_load``: "point" (a nodal force) or "kernel" (a body force over a Wendland
    kernel of radius ``control_radius_m``, m); ``control_mode``: "force" (the unknowns are
    the loads) or "displacement" (the sites are held at unknown displacements; with kernel
    loads they also carry their loads, and their reactions beyond them are penalized by
    ``reaction_weight``, scaled units like gamma_f, not decayed).
    """

    control_mode: str = "displacement"
    control_load: str = "kernel"
    control_radius_m: float = 0.01
    reaction_weight: float = 0.1

    def __post_init__(self):
        _choice("control_mode", self.control_mode, MODES, "mode")
        _choice("control_load", self.control_load, LOADS, "load")
        _number("control_radius_m", self.control_radius_m, self.control_radius_m > 0,
                "must be a positive length in m (the kernel radius; control_load = \"point\" for point forces)")
        _number("reaction_weight", self.reaction_weight, self.reaction_weight > 0,
                "must be > 0 (the weight of the held sites' reactions)")

    @property
    def held(self) -> bool:
        """The sites are held at displacements (displacement mode)."""
        return self.control_mode == "displacement"

    @property
    def radius_m(self) -> float:
        """The load kernel's radius (m); 0 for point forces."""
        return self.control_radius_m if self.control_load == "kernel" else 0.0


@dataclass(frozen=True)
class MaterialFit:
    """The per-tet materials of the optimized tets (fenics_face.optimize.material_parameters).

    ``material_parameterization``: "lame_log" (free log mu, log lambda; both within
    [1/b, b] x their start, b = ``material_bound``) or "soft_tissue" (mu within b of its
    start, nu in [``poisson_min``, ``poisson_max``]). ``optimize_materials = False``: the
    materials stay the scene's.
    """

    optimize_materials: bool = True
    material_parameterization: str = "soft_tissue"
    material_bound: float = 10.0
    poisson_min: float = 0.3
    poisson_max: float = 0.49

    def __post_init__(self):
        _flag("optimize_materials", self.optimize_materials)
        _choice("material_parameterization", self.material_parameterization, MATERIAL_KINDS, "parameterization")
        _number("material_bound", self.material_bound, self.material_bound > 1, "must be > 1")
        _number("poisson_min", self.poisson_min, -1 < self.poisson_min < self.poisson_max,
                "must lie in (-1, poisson_max)")
        _number("poisson_max", self.poisson_max, self.poisson_min < self.poisson_max < 0.5,
                "must lie in (poisson_min, 0.5)")

    @property
    def nu_range(self) -> tuple[float, float]:
        return (self.poisson_min, self.poisson_max)


@dataclass(frozen=True)
class TetBarriers:
    """The tet barriers (fenics_face.optimize.tet_barrier); ``barrier_weight`` 0: none.

    Two residuals per tet: one growing as its volume ratio J falls from
    ``barrier_j_active`` to ``barrier_j_floor`` (crushed), one as its isochoric stretch
    grows from ``barrier_stretch_active`` to ``barrier_stretch_limit`` (torn); states
    beyond are rejected.
    """

    barrier_weight: float = 1.0
    barrier_j_active: float = 0.5
    barrier_j_floor: float = 0.3
    barrier_stretch_active: float = 2.0
    barrier_stretch_limit: float = 3.0

    def __post_init__(self):
        _number("barrier_weight", self.barrier_weight, self.barrier_weight >= 0, "must be >= 0 (0: no tet barriers)")
        _number("barrier_j_floor", self.barrier_j_floor, 0 <= self.barrier_j_floor < self.barrier_j_active,
                "must lie in [0, barrier_j_active) (a tet volume ratio J)")
        _number("barrier_j_active", self.barrier_j_active, self.barrier_j_floor < self.barrier_j_active < 1,
                "must lie in (barrier_j_floor, 1) (a tet volume ratio J)")
        _number("barrier_stretch_active", self.barrier_stretch_active,
                1 < self.barrier_stretch_active < self.barrier_stretch_limit,
                "must lie in (1, barrier_stretch_limit) (a stretch)")
        _number("barrier_stretch_limit", self.barrier_stretch_limit,
                self.barrier_stretch_active < self.barrier_stretch_limit,
                "must be above barrier_stretch_active (a stretch)")


@dataclass(frozen=True)
class Safeguards:
    """What an LM trial point must satisfy (None / False: off).

    ``control_step_limit``: a held site moves at most this x the shortest rest edge of its
    tets per step; ``material_step_limit``: any material parameter changes by at most this
    per step; ``min_volume_ratio``: a trial equilibrium whose smallest tet J falls below it
    (and below the accepted state's) is rejected; ``stable_only``: trial equilibria (any,
    by Newton on the residual) are kept only when stable with their sites held;
    ``trial_load_steps``: a trial whose solve fails (it stalls, or cannot start: a contact
    scene's held sites jumping through a surface) is solved again from the last accepted
    state, its change of loads and held displacements applied in increments, before LM
    rejects it (``FaceProblem.solve_target``).
    """

    control_step_limit: float | None = None
    material_step_limit: float | None = 1.0
    min_volume_ratio: float | None = None
    stable_only: bool = True
    trial_load_steps: bool = False

    def __post_init__(self):
        _optional("control_step_limit", self.control_step_limit, lambda v: v > 0,
                  "must be > 0 (a fraction of the shortest tet edge)")
        _optional("material_step_limit", self.material_step_limit, lambda v: v > 0,
                  "must be > 0 (in material parameters)")
        _optional("min_volume_ratio", self.min_volume_ratio, lambda v: v < 1, "must be < 1 (a tet volume ratio J)")
        _flag("stable_only", self.stable_only)
        _flag("trial_load_steps", self.trial_load_steps)


@dataclass(frozen=True)
class FitSchedule:
    """Step 2: the Levenberg-Marquardt fits, outer iteration by outer iteration.

    Per outer iteration k (at most ``outer_iterations``; stop when ``patience`` of them in a
    row each gain less than ``min_relative_progress``) with gamma_f,k = ``gamma_f``
    ``gamma_decay``^k (force regularization, scaled units) and likewise ``gamma_m``
    (material smoothness): with
    ``joint_fit`` one LM over every target's site unknowns and the materials
    (``material_iterations`` iterations), else the paper's alternation: a force LM per
    target (``force_iterations``), then a material LM over all (``material_iterations``).
    ``balance_targets``: each target's fit rows weighted so that all start at the broadest
    one's fit cost (FaceProblem.balance_targets); False: the paper's plain sum.
    ``patience`` above 1 keeps going across a plateau: with gamma_f still restraining the
    forces an outer iteration can gain little, and the next ones, at a tenth of it, much
    (docs/physics.md).
    """

    gamma_f: float = 1e-3
    gamma_m: float = 1e-5
    gamma_decay: float = 0.3
    outer_iterations: int = 10
    force_iterations: int = 8
    material_iterations: int = 10
    min_relative_progress: float = 1e-3
    patience: int = 1
    joint_fit: bool = True
    balance_targets: bool = False

    def __post_init__(self):
        _number("gamma_f", self.gamma_f, self.gamma_f >= 0, "must be >= 0")
        _number("gamma_m", self.gamma_m, self.gamma_m >= 0, "must be >= 0")
        _number("gamma_decay", self.gamma_decay, 0 < self.gamma_decay <= 1, "must lie in (0, 1]")
        _number("outer_iterations", self.outer_iterations, self.outer_iterations >= 0, "must be >= 0")
        _number("force_iterations", self.force_iterations, self.force_iterations >= 1, "must be >= 1")
        _number("material_iterations", self.material_iterations, self.material_iterations >= 1, "must be >= 1")
        _number("min_relative_progress", self.min_relative_progress, self.min_relative_progress >= 0,
                "must be >= 0")
        _integer("patience", self.patience, 1)
        _flag("joint_fit", self.joint_fit)
        _flag("balance_targets", self.balance_targets)


GROUPS = {"search": ControlSearch, "control": SiteControl, "materials": MaterialFit, "barriers": TetBarriers,
          "safeguards": Safeguards, "fit": FitSchedule}
#: flat key (a scene's [optimization] key) -> its group
GROUP_OF = {f.name: group for group, cls in GROUPS.items() for f in dataclasses.fields(cls)}
#: flat key -> its kind (fenics_face.typed_values)
KIND_OF = {f.name: {"bool": "bool", "int": "int", "str": "str", "tuple": "int_table"}.get(
    str(f.type).replace(" | None", ""), "float") for cls in GROUPS.values() for f in dataclasses.fields(cls)}
#: flat keys that may be None (off)
OPTIONAL = {f.name for cls in GROUPS.values() for f in dataclasses.fields(cls) if "None" in str(f.type)}


@dataclass(frozen=True)
class Formulation:
    """The fit as one value: its groups (module docstring) and the preset it started from."""

    preset: str = "sound"
    search: ControlSearch = field(default_factory=ControlSearch)
    control: SiteControl = field(default_factory=SiteControl)
    materials: MaterialFit = field(default_factory=MaterialFit)
    barriers: TetBarriers = field(default_factory=TetBarriers)
    safeguards: Safeguards = field(default_factory=Safeguards)
    fit: FitSchedule = field(default_factory=FitSchedule)

    def __post_init__(self):
        held_kernel = self.holds_kernel_sites
        if held_kernel and not (self.fit.joint_fit and self.materials.optimize_materials):
            raise InputError("joint_fit", "held sites with kernel loads (control_mode = \"displacement\", "
                                          "control_load = \"kernel\") are fitted with the materials: "
                                          "needs joint_fit = true")
        if self.fit.joint_fit and self.control.control_mode != "force" and not held_kernel:
            raise InputError("joint_fit", "fits forces and materials together: needs control_mode = "
                                          "\"force\" or kernel loads")

    @property
    def holds_kernel_sites(self) -> bool:
        """Sites held at displacements that also carry kernel loads."""
        return self.control.held and self.control.control_load == "kernel"

    def replace(self, source: str = "optimization settings:", **values) -> "Formulation":
        """This formulation with flat keys changed (e.g. ``outer_iterations=2``).

        Parameters
        ----------
        source : str
            Prefixes the key in errors, e.g. ``scene.toml: [optimization]``.
        **values
            Flat keys (``GROUP_OF``) and their values, typed as a scene's.

        Returns
        -------
        Formulation
            A new value (this one is unchanged); its preset name is kept.

        Raises
        ------
        InputError
            Naming ``source`` and the key: an unknown key, a value of the wrong kind, or one
            a group (or the combination) rejects.
        """
        try:
            changed: dict = {}
            for key, value in values.items():
                if key not in GROUP_OF:
                    raise InputError(key, f"unknown key (known keys: formulation, {', '.join(sorted(GROUP_OF))})")
                checked = None if value is None and key in OPTIONAL else typed(key, value, KIND_OF[key])
                changed.setdefault(GROUP_OF[key], {})[key] = checked
            groups = {g: dataclasses.replace(getattr(self, g), **kv) for g, kv in changed.items()}
            return dataclasses.replace(self, **groups)
        except InputError as exc:
            raise InputError(f"{source} {exc.source}", exc.problem) from None

    def flat(self) -> dict:
        """Every flat key and its value."""
        return {key: getattr(getattr(self, group), key) for key, group in GROUP_OF.items()}

    def differences(self) -> dict:
        """The flat keys whose values differ from the preset's."""
        base = PRESETS[self.preset].flat() if self.preset in PRESETS else {}
        return {k: v for k, v in self.flat().items() if base.get(k, object()) != v}

    def describe(self) -> str:
        """One line: the preset and what differs from it."""
        diff = self.differences()
        return f"formulation {self.preset!r}" + (
            " with " + ", ".join(f"{k} = {v!r}" for k, v in diff.items()) if diff else "")


#: the shipped fit (the default): the group defaults
SOUND = Formulation()
#: the poster's formulation: point forces, free log mu and log lambda, alternating force and
#: material LM, no barriers or stability test; with the search and LM settings of the
#: README's comparison row (docs/results.md, "The paper's formulation on the same scene")
PAPER = Formulation(
    preset="paper",
    control=SiteControl(control_mode="force", control_load="point", reaction_weight=1.0),
    materials=MaterialFit(material_parameterization="lame_log", material_bound=50.0),
    barriers=TetBarriers(barrier_weight=0.0),
    safeguards=Safeguards(stable_only=False),
    fit=FitSchedule(outer_iterations=16, force_iterations=6, joint_fit=False),
)
PRESETS = {"sound": SOUND, "paper": PAPER}


def formulation_of(table: dict, source: str = "optimization settings:") -> Formulation:
    """The formulation a flat table asks for: its preset (``formulation``, default "sound")
    with the table's other keys.

    Parameters
    ----------
    table : dict
        A scene's ``[optimization]`` table (or the same keys in code).
    source : str
        Prefixes the key in errors, e.g. ``scene.toml: [optimization]``.

    Returns
    -------
    Formulation

    Raises
    ------
    InputError
        Naming ``source`` and the key (an unknown preset or key, a bad value).
    """
    values = dict(table)
    name = values.pop("formulation", "sound")
    if name not in PRESETS:
        raise InputError(f"{source} formulation",
                         f"{name!r} is not a known formulation (known: {', '.join(repr(p) for p in PRESETS)})")
    return PRESETS[name].replace(source, **values)
