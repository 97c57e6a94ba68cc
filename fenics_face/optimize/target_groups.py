"""The targets of a fit split over groups of ranks: each group fits its share, the shared
material step sees them all.

``mpirun -n K`` splits the ranks into G groups (``MPI.Comm.Split``): group g holds its
share of the targets and its own copy of the flesh model on its ranks (one rank per group:
a serial model; several: the model distributed over them, docs/mpi.md). Every exchange
waits for the slowest group, so the shares are balanced by an estimate of each target's
cost (``estimated_costs``: the square of its sculpt's largest skin move; a jaw opening that
moves the skin 3 cm costs several times a shape that moves it 1 cm): the largest first,
each to the group with the least so far; without estimates, blocks of equal count in scene
order. Targets with the same jaw pose (``same_pose_targets``: a jaw shape and its
correctives) go to one group together while their summed estimate is at most a group's fair
share: the later ones start from the first's jaw-only equilibrium and its relief, the
costliest solve of a jaw opening (docs/mpi.md), which two groups would each solve. A
target's control search, its force fits and its equilibria are its group's alone. The
materials are one flesh: the material (and joint) least-squares problem stacks every
target's rows, so its residual is gathered from the groups and its transposed products
summed over them. Every group then runs the same Levenberg-Marquardt on the same
numbers: the stacked unknowns and rows are in group order (each group's targets in scene
order) and the sums are taken in group order on every rank (an allgather, then a
fixed-order sum, not an MPI reduction whose order may differ by rank), so all groups take
identical steps and the arithmetic does not depend on how the targets were split, to
round-off (which a fit's path may amplify: docs/mpi.md).

The estimate is only a start: before each outer iteration after the first the optimizer
gathers what every target's solves cost in the last one (its solver work: Newton
iterations and linearization products, counted, not timed, so that a run splits alike
every time: ``forward_maps.PRODUCT_WORK``), and when the shares ``shares`` makes of that
work would lower the busiest group's by at least ``REBALANCE_GAIN``, the targets that
change groups are handed over with their state (``FaceProblem.packed_target``), as a
resumed run would continue them (docs/mpi.md).

Ranks with the same place in their group form the ``across`` communicator: that is where
the groups exchange. With G = 1 (one rank, or ``--target-groups 1``) every function here is
the identity and the fit is exactly the ungrouped one.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from mpi4py import MPI
from scipy.sparse.linalg import LinearOperator

from ..errors import InputError, SolverError
from .jaw_pose import SAME_JAW_POSE_M

#: the busiest group's work must fall by at least this fraction for targets to change groups
REBALANCE_GAIN = 0.05


def busiest(share_list, costs: dict) -> float:
    """The largest total of ``costs`` over the shares (the work the slowest group has)."""
    return max(sum(float(costs[name]) for name in share) for share in share_list)


def estimated_costs(rest: np.ndarray, targets: dict) -> dict:
    """name -> the estimated cost of fitting the target (m^2): the square of the largest
    distance its sculpt moves a skin vertex from ``rest`` (a larger move takes more load
    steps and a stiffer fit). What contact costs it does not see (docs/mpi.md)."""
    rest = np.asarray(rest, dtype=float)
    return {name: float(np.max(np.sum((np.asarray(y, dtype=float) - rest) ** 2, axis=1)))
            for name, y in targets.items()}


def same_pose_targets(scene) -> list[tuple]:
    """The targets of ``scene`` that share a jaw pose, in bunches of two or more (scene order
    in each, bunches by their first): poses taken from the sculpted teeth (``[jaw] pose =
    "teeth"``) that move no rest lower-teeth vertex farther apart than SAME_JAW_POSE_M, the
    optimizer's test for one jaw start (``Optimizer._same_jaw_pose``, on the mandible nodes).
    Empty without a jaw or with fitted poses."""
    teeth, poses = scene.teeth, scene.jaw_poses
    if scene.jaw is None or scene.jaw.pose != "teeth" or teeth is None or not poses:
        return []
    bunches: list[list[str]] = []
    placed = {}
    for name in scene.targets:
        if name not in poses:
            continue
        moved = poses[name].apply(teeth.lower_vertices)
        for bunch in bunches:
            if np.max(np.linalg.norm(moved - placed[bunch[0]], axis=1)) <= SAME_JAW_POSE_M:
                bunch.append(name)
                break
        else:
            bunches.append([name])
            placed[name] = moved
    return [tuple(b) for b in bunches if len(b) > 1]


def shares(names, count: int, costs: dict | None = None, together=()) -> list[tuple]:
    """The targets of each of ``count`` groups, each share in scene order. With ``costs``
    (name -> estimate): the costliest first, each to the group whose share costs least so
    far (the first of equals); without: blocks of equal count in scene order.

    ``together``: bunches of names (``same_pose_targets``) each placed as one, its cost the
    sum of its members', when that sum is at most a fair share (the total over ``count``)
    and there are still ``count`` pieces to place; a larger bunch (a rig's many shapes at
    the closed jaw) is placed target by target."""
    names = tuple(names)
    if costs is None:
        bounds = [len(names) * g // count for g in range(count + 1)]
        return [names[bounds[g]:bounds[g + 1]] for g in range(count)]
    index = {name: i for i, name in enumerate(names)}
    fair = sum(float(costs[name]) for name in names) / count
    pieces = {i: [i] for i in range(len(names))}          # first member -> members
    cost = {i: float(costs[name]) for i, name in enumerate(names)}
    for bunch in together:
        members = sorted(index[name] for name in bunch if name in index)
        if len(members) < 2 or len(pieces) - len(members) + 1 < count:
            continue
        summed = sum(cost[i] for i in members)
        if summed <= fair and all(i in pieces for i in members):
            for i in members:
                del pieces[i], cost[i]
            pieces[members[0]], cost[members[0]] = members, summed
    totals, groups = [0.0] * count, [[] for _ in range(count)]
    for first in sorted(pieces, key=lambda first: (-cost[first], first)):
        g = min(range(count), key=lambda g: (totals[g], g))
        totals[g] += cost[first]
        groups[g].extend(pieces[first])
    return [tuple(names[i] for i in sorted(m)) for m in groups]


@dataclass
class TargetGroups:
    """Which targets this rank's group fits, and the exchanges between groups.

    Attributes: ``comm``, this group's ranks (the model's communicator); ``across``, this
    rank and its counterparts in the other groups; ``index`` and ``count``, this group's
    place and the number of groups; ``names``, every target in scene order; ``mine``, this
    group's targets (the optimizer moves them between groups with ``rebalance``: module
    docstring); ``waited_seconds``, this rank's time in the exchanges (``gather``: mostly
    waiting for the slowest group).
    """

    comm: MPI.Comm
    across: MPI.Comm
    index: int
    count: int
    names: tuple
    mine: tuple
    waited_seconds: float = 0.0
    rebalance: bool = True
    first: tuple = ()          # every group's share as split (a run starts from it: Optimizer.run)

    def __post_init__(self):
        if not self.first:
            self.first = tuple(self.gather(self.mine)) if self.count > 1 else (self.mine,)

    @classmethod
    def split(cls, world: MPI.Comm, names: list[str], count: int | None = None,
              costs: dict | None = None, rebalance: bool = True, together=()) -> "TargetGroups":
        """Split ``world`` into ``count`` groups over the targets ``names`` (collective).

        Parameters
        ----------
        world : mpi4py.MPI.Comm
            All the ranks of the run.
        names : list of str
            The targets, in scene order.
        count : int, optional
            The number of groups; default the largest that divides the ranks and is at most
            the targets. Every group has world.size // count ranks: the exchanges pair
            each rank with its counterparts in the other groups, so the groups must be
            equal (with one more rank in some, that rank would have no counterpart and
            its group's ranks would see different sums).
        costs : dict, optional
            name -> the target's estimated cost (``estimated_costs``): the shares are
            balanced by it (``shares``). Default: blocks of equal count in scene order.
        rebalance : bool
            Let the optimizer move targets between the groups by their measured solver
            work (module docstring); False: the shares stay these.
        together : sequence of tuples, optional
            Bunches of targets to place in one group (``same_pose_targets``; ``shares``).

        Returns
        -------
        TargetGroups

        Raises
        ------
        InputError
            ``count`` below 1, above the number of ranks or of targets, or not dividing the
            ranks.
        """
        names = tuple(names)
        most = min(world.size, max(len(names), 1))
        if count is None:
            count = max(c for c in range(1, most + 1) if world.size % c == 0)
        count = int(count)
        if not 1 <= count <= most:
            raise InputError("--target-groups", f"must be between 1 and {min(world.size, len(names))} "
                                                f"(the ranks: {world.size}, the targets: {len(names)}), got {count}")
        if world.size % count:
            raise InputError("--target-groups", f"{count} groups do not divide the {world.size} ranks equally; "
                                                f"take a divisor of {world.size}")
        index = world.rank * count // world.size
        comm = world.Split(color=index, key=world.rank) if count > 1 else world
        across = world.Split(color=comm.rank, key=index) if count > 1 else MPI.COMM_SELF
        return cls(comm, across, index, count, names, shares(names, count, costs, together)[index],
                   rebalance=bool(rebalance))

    @classmethod
    def of_scene(cls, world: MPI.Comm, scene, count: int | None = None, rebalance: bool = True) -> "TargetGroups":
        """``split`` over a scene's targets (its ``targets``: name -> sculpted skin, m), the
        shares balanced by ``estimated_costs`` from its rest skin (``skin_vertices``), the
        targets of one jaw pose together (``same_pose_targets``)."""
        return cls.split(world, list(scene.targets), count, estimated_costs(scene.skin_vertices, scene.targets),
                         rebalance, same_pose_targets(scene))

    @classmethod
    def single(cls, comm: MPI.Comm, names: list[str]) -> "TargetGroups":
        """One group holding every target (the ungrouped fit)."""
        names = tuple(names)
        return cls(comm, MPI.COMM_SELF, 0, 1, names, names)

    @property
    def is_grouped(self) -> bool:
        return self.count > 1

    def gather(self, value) -> list:
        """``value`` of every group, in group order (every rank gets the list)."""
        if self.count == 1:
            return [value]
        start = time.perf_counter()
        try:
            return self.across.allgather(value)
        finally:
            self.waited_seconds += time.perf_counter() - start

    def concatenate(self, array: np.ndarray) -> np.ndarray:
        """The groups' arrays one after the other (group order)."""
        return np.asarray(array) if self.count == 1 else np.concatenate(self.gather(np.asarray(array)))

    def sum(self, value):
        """The sum over the groups of a float or array, in group order on every rank."""
        if self.count == 1:
            return value
        parts = self.gather(value)
        total = parts[0]
        for part in parts[1:]:
            total = total + part
        return total

    def any(self, mask: np.ndarray) -> np.ndarray:
        """The union over the groups of a bool array."""
        if self.count == 1:
            return mask
        return np.logical_or.reduce(self.gather(np.asarray(mask, dtype=bool)))

    def collective(self, function, *args):
        """``function(*args)`` on every group; an error one group raises is raised by every
        group (so no group waits for the others in an exchange): a SolverError or InputError
        as itself, any other exception (a bug, a PETSc or memory error) on its own group as
        it was and on the others as a SolverError naming it."""
        if self.count == 1:
            return function(*args)
        value, failure, unexpected = None, None, None
        try:
            value = function(*args)
        except (SolverError, InputError) as exc:
            failure = (type(exc).__name__, exc.source if isinstance(exc, InputError) else None,
                       exc.problem if isinstance(exc, InputError) else str(exc))
        except Exception as exc:       # noqa: BLE001 -- re-raised below, after the others heard of it
            unexpected = exc
            failure = ("Exception", None, f"{type(exc).__name__}: {exc}")
        failures = [(g, f) for g, f in enumerate(self.gather(failure)) if f is not None]
        if unexpected is not None:
            raise unexpected
        if failures:
            g, (kind, source, problem) = failures[0]
            if kind == "InputError" or source is not None:
                raise InputError(source, problem)
            raise SolverError(f"(target group {g}) {problem}")
        return value

    def stacked_map(self, residual, jacobian, force_slice: slice, num_forces: int, num_local_forces: int):
        """The groups' least-squares maps as one: rows stacked in group order.

        Each group's map takes x_local = [its targets' site unknowns; p]; the stacked map takes
        x = [every target's site unknowns, in group order; p], this group's at ``force_slice``.

        Parameters
        ----------
        residual, jacobian : callable
            This group's residual(x_local) and jacobian(x_local) (a LinearOperator).
        force_slice : slice
            Where this group's site unknowns sit in x.
        num_forces, num_local_forces : int
            The number of site unknowns of all targets and of this group's.

        Returns
        -------
        residual, jacobian : callable
            Of the whole x.
        """
        if self.count == 1:
            return residual, jacobian

        def local(x):
            x = np.asarray(x, dtype=float)
            return np.concatenate([x[force_slice], x[num_forces:]])

        def stacked_residual(x):
            return self.concatenate(self.collective(residual, local(x)))

        def stacked_jacobian(x):
            J = self.collective(jacobian, local(x))
            rows = self.gather(J.shape[0])
            first = int(sum(rows[:self.index]))
            n = len(x)

            def matvec(v):
                return self.concatenate(J.matvec(local(v)))

            def rmatvec(w):
                g = J.rmatvec(np.asarray(w, dtype=float).reshape(-1)[first:first + J.shape[0]])
                whole = np.zeros(n)
                whole[force_slice] = g[:num_local_forces]
                whole[num_forces:] = g[num_local_forces:]
                return self.sum(whole)

            return LinearOperator((int(sum(rows)), n), matvec=matvec, rmatvec=rmatvec, dtype=float)

        return stacked_residual, stacked_jacobian
