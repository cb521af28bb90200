"""One particle's factor graph: its own iSAM2, a fixed-lag fold of old steps, step control.

Variables: the rest pose o_r (:data:`REST`, a Pose3), and at each contact step t the contact
point c_t and force f_t (:func:`contact_key`, :func:`force_key`, Point3s, world frame, m and N).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import gtsam
import numpy as np

from estimation.tacgraph.config import TacGraphConfig
from estimation.tacgraph.schedule import StepCheck, check_step

#: The rest pose o_r's key.
REST = gtsam.symbol("o", 0)
# Priors that hold iSAM2 at a Levenberg-Marquardt answer (see ParticleGraph.hold).
_PIN_POSE = gtsam.noiseModel.Isotropic.Sigma(6, 1e-7)
_PIN_POINT = gtsam.noiseModel.Isotropic.Sigma(3, 1e-7)


def contact_key(t: int) -> int:
    """The key of the contact point c_t."""
    return gtsam.symbol("c", t)


def force_key(t: int) -> int:
    """The key of the contact force f_t."""
    return gtsam.symbol("f", t)


def _subset(values: gtsam.Values, keys: Sequence[int]) -> gtsam.Values:
    """The entries of ``values`` at ``keys`` (o_r a Pose3, the others Point3s)."""
    subset = gtsam.Values()
    for key in keys:
        if key == REST:
            subset.insert(key, values.atPose3(key))
        else:
            subset.insert(key, values.atPoint3(key))
    return subset


class RedoRequest(NamedTuple):
    """A contact step that step control wants redone (see :meth:`ParticleGraph.add`).

    Attributes:
        check: Why: an overshoot (redo from the previous estimate) or a rise (from the result).
        previous_cost: H before the step.
        start: The values to redo the step from.
        start_cost: H at ``start``.
    """

    check: StepCheck
    previous_cost: float
    start: gtsam.Values
    start_cost: float


class ParticleGraph:
    """One particle: its own iSAM2, and a copy of its factors for scoring and redoing.

    Attributes:
        isam: The particle's iSAM2 (Gauss-Newton steps).
        rest_T: (4, 4) its rest pose o_r, gripper frame.
        values: Its current estimate of every variable (empty before the first step).
        cost: H at that estimate (+inf before the first step and once a solve failed).
        alive: Still updated (see the schedule's retirement rules).
        fixed: The t = 0 factors, nonlinear for good.
        steps: Per kept nonlinear step: its (iSAM2 factor index, factor) pairs.
        folded: (iSAM2 index, factor) of the one Gaussian factor of the folded steps, or None.
        folded_priors: The folded steps' priors on their own c and f, left in iSAM2 so that
            those variables stay determined; no other factor touches them any more.
        pins: iSAM2 indices of the priors that hold the particle at a redone step's answer.
    """

    def __init__(self, rest_T: np.ndarray, config: TacGraphConfig):
        threshold = config.relinearize
        params = gtsam.ISAM2Params()
        params.setOptimizationParams(gtsam.ISAM2GaussNewtonParams())
        thresholds = gtsam.ISAM2ThresholdMap()
        rotation_rad, translation_m = threshold.rest
        thresholds.insert(("o", np.array([rotation_rad] * 3 + [translation_m] * 3)))
        thresholds.insert(("c", np.full(3, threshold.contact_m)))
        thresholds.insert(("f", np.full(3, threshold.force_n)))
        params.setRelinearizeThreshold(thresholds)
        params.relinearizeSkip = 1
        self.isam = gtsam.ISAM2(params)
        self.rest_T = rest_T
        self.values = gtsam.Values()
        self.cost = np.inf
        self.alive = True
        self.fixed: list[gtsam.NonlinearFactor] = []
        self.steps: list[list[tuple[int, gtsam.NonlinearFactor]]] = []
        self.folded: tuple[int | None, gtsam.LinearContainerFactor] | None = None
        self.folded_priors: list[gtsam.NonlinearFactor] = []
        self.pins: list[int] = []
        self._iterations = config.isam_iterations
        self._lag = config.marginalize_lag
        self._step_control = config.step_control
        self._rise_limit = config.redo_rise
        self._rest_threshold = np.repeat(threshold.rest, 3)
        self._scored_rest: gtsam.Pose3 | None = None
        # Marquardt's diagonal damping: the variables are in m, rad and N with mm-level
        # sigmas, so a damping of lambda * I would need lambda ~ 1e8 to bite (GTSAM's default
        # upper bound is 1e5, and LM stalls at its start).
        self._lm_params = gtsam.LevenbergMarquardtParams()
        self._lm_params.setMaxIterations(config.lm_iterations)
        self._lm_params.setDiagonalDamping(True)
        self._lm_params.setlambdaUpperBound(1e12)
        # Back in the basin is enough (the next steps refine it): stop at a 1 % gain.
        self._lm_params.setRelativeErrorTol(1e-2)

    def add(
        self, factors: gtsam.NonlinearFactorGraph, values: gtsam.Values, foldable: bool = True
    ) -> RedoRequest | None:
        """Adds one step's factors and new variables, and solves.

        Once ``marginalize_lag`` steps are kept, the oldest one's nonlinear factors are first
        folded into the Gaussian factor on o_r (:meth:`_fold_oldest`). ``foldable=False``
        (the t = 0 factors: h1, h2 and the rest prior) keeps these factors nonlinear for good.

        Returns:
            With step control, a contact step whose Gauss-Newton result needs redoing
            (:func:`~estimation.tacgraph.schedule.check_step`): from the previous estimate,
            the new variables at their guesses, where the result's H is above theirs (the step
            overshot); from the result where its H rose by more than ``redo_rise`` (it may not
            have converged). Else None.
        """
        previous, previous_cost = self.values, self.cost
        try:
            removed: list[int] = []
            if foldable and len(self.steps) >= self._lag:
                factors, removed = self._fold_oldest(factors)
            removed, self.pins = removed + self.pins, []
            result = self.isam.update(factors, values, removed)
            indices = list(result.getNewFactorsIndices())
            if self.folded is not None and self.folded[0] is None:
                self.folded = (indices[-1], self.folded[1])  # the merged factor went last
            for _ in range(self._iterations):
                self.isam.update()
            self.values = self.isam.calculateEstimate()
        except RuntimeError:  # indeterminant system, or a solver failure: this particle is out
            self.alive, self.cost = False, np.inf
            return None
        if not foldable:
            self.fixed += [factors.at(i) for i in range(factors.size())]
        else:  # this step's nonlinear factors, for the fold that will take them
            self.steps.append(
                [
                    (index, factors.at(i))
                    for i, index in enumerate(indices)
                    if not isinstance(factors.at(i), gtsam.LinearContainerFactor)
                ]
            )
        self.rest_T = self.values.atPose3(REST).matrix()
        self.cost = self._cost(factors)
        self.alive = bool(np.isfinite(self.cost) and np.all(np.isfinite(self.rest_T)))
        if self._step_control and previous.size() and values.size() and self.alive:
            # H had the step stayed put: H before it plus the new factors at the previous
            # estimate and the new variables' guesses (the folded Gaussian stands for factors
            # already counted in H, so it is left out).
            start = gtsam.Values(previous)
            start.insert(values)
            added = sum(
                factors.at(i).error(start)
                for i in range(factors.size())
                if not isinstance(factors.at(i), gtsam.LinearContainerFactor)
            )
            stay_cost = previous_cost + added
            check = check_step(self.cost, previous_cost, stay_cost, self._rise_limit)
            if check is StepCheck.OVERSHOOT:
                return RedoRequest(check, previous_cost, start, stay_cost)
            if check is StepCheck.RISE:
                return RedoRequest(check, previous_cost, gtsam.Values(self.values), self.cost)
        return None

    def redo_step(self, start: gtsam.Values) -> None:
        """Redoes a contact step by Levenberg-Marquardt from ``start``, and holds the answer.

        iSAM2 has no step control, and a new contact can make its undamped step overshoot
        along the directions the touch leaves open. Levenberg-Marquardt solves the same graph
        from ``start`` (the previous estimate, or the Gauss-Newton result that may have
        stopped short: :meth:`add`), and :meth:`hold` keeps iSAM2 at its answer until the
        next step, as a Gauss-Newton step from that answer, taken at once, would overshoot
        again.

        LM solves the window (:meth:`window`): the folded steps' contact points and forces
        have nothing but their priors left, so they cannot move o_r, and solving them too
        would make each redo grow with T. If LM fails, the Gauss-Newton result stays.
        """
        graph, keys = self.window()
        window_start = _subset(start, keys)
        try:
            optimizer = gtsam.LevenbergMarquardtOptimizer(graph, window_start, self._lm_params)
            optimum = optimizer.optimize()
            cost = optimizer.error()  # H of the window at LM's answer, as LM last evaluated it
        except RuntimeError:
            return
        outside = sum(prior.error(self.values) for prior in self.folded_priors)
        self.hold(optimum, float(cost + outside), keys)

    def window(self) -> tuple[gtsam.NonlinearFactorGraph, list[int]]:
        """The factors that still bear on o_r, and their variables' keys.

        The t = 0 factors, the kept steps' factors and the folded steps' Gaussian. The rest
        of iSAM2's graph is the folded steps' priors on their own c and f (and removed, empty
        slots).
        """
        graph = gtsam.NonlinearFactorGraph()
        for factor in self.fixed:
            graph.add(factor)
        for step in self.steps:
            for _, factor in step:
                graph.add(factor)
        if self.folded is not None:
            graph.add(self.folded[1])
        return graph, graph.keyVector()

    def hold(self, values: gtsam.Values, cost: float, keys: Sequence[int] | None = None) -> None:
        """Moves the particle to ``values``, whose H is ``cost``, if that is below its H.

        Tight priors on every variable of the window (:meth:`window`; ``keys``, its keys,
        where the caller has them) hold iSAM2 there until the next step removes them. With
        the previous estimate (and the new variables' guesses) as ``values``, this rejects an
        overshooting Gauss-Newton step, as LM rejects a step that raises its cost, without
        LM's iterations. If the pinned solve fails, the Gauss-Newton result stays.
        """
        if not cost < self.cost:
            return
        try:
            pins = gtsam.NonlinearFactorGraph()
            for key in keys if keys is not None else self.window()[1]:
                if key == REST:
                    pins.add(gtsam.PriorFactorPose3(key, values.atPose3(key), _PIN_POSE))
                else:
                    pins.add(gtsam.PriorFactorPoint3(key, values.atPoint3(key), _PIN_POINT))
            self.pins = list(self.isam.update(pins, gtsam.Values()).getNewFactorsIndices())
            self.values = self.isam.calculateEstimate()
        except RuntimeError:
            return
        self.rest_T = self.values.atPose3(REST).matrix()
        self.cost = float(cost)
        self._scored_rest = None
        self.alive = bool(np.isfinite(self.cost) and np.all(np.isfinite(self.rest_T)))

    def _fold_oldest(
        self, factors: gtsam.NonlinearFactorGraph
    ) -> tuple[gtsam.NonlinearFactorGraph, list[int]]:
        """Folds the oldest kept step into one Gaussian factor on o_r (a fixed-lag smoother).

        Its contact point and force are marginalised out of its factors at the current
        estimate. Every factor touches o_r, so without this each relinearisation of o_r would
        relinearise every past step: O(T) per update instead of O(1). That step's weak priors
        on c and f stay, so those variables remain determined. The latest steps (and the
        t = 0 geometry, h1) stay nonlinear: folding while the estimate still moves would
        freeze a poor linearisation. The previous folded factor, moved to the current
        estimate (as iSAM2 relinearises it anyway), is summed in: one Gaussian factor for all
        folded steps, not one more per step, which would make the update grow with T.

        Returns:
            The new factors with the folded one appended, and the iSAM2 indices to remove.
        """
        estimate = self.isam.calculateEstimate()
        old = gtsam.NonlinearFactorGraph()
        removed: list[int] = []
        eliminate: list[int] = []
        oldest = self.steps.pop(0)
        for index, factor in oldest:
            if isinstance(factor, gtsam.PriorFactorPoint3):
                self.folded_priors.append(factor)  # kept: see the docstring
                continue
            old.add(factor)
            removed.append(index)
            eliminate += [key for key in factor.keys() if key != REST and key not in eliminate]
        if old.size() == 0:
            return factors, []
        linear = old.linearize(estimate)
        if eliminate:
            _, linear = linear.eliminatePartialMultifrontal(gtsam.Ordering(eliminate))
        if self.folded is not None:
            folded_index, previous = self.folded
            assert folded_index is not None  # set by add() once the factor was in iSAM2
            linear.push_back(previous.linearize(estimate))
            removed.append(folded_index)
        merged = gtsam.LinearContainerFactor(gtsam.HessianFactor(linear), estimate)
        folded = gtsam.NonlinearFactorGraph(factors)
        folded.add(merged)
        self.folded = (None, merged)  # its iSAM2 index is set once it is added
        self._scored_rest = None  # the graph changed: score it afresh
        return folded, removed

    def _cost(self, new_factors: gtsam.NonlinearFactorGraph) -> float:
        """H at the current estimate.

        Re-evaluating every factor is O(T); like iSAM2's own relinearisation, the old factors
        are re-scored only once o_r has moved by more than the threshold since they were last
        scored, otherwise only the new factors are added.
        """
        rest = gtsam.Pose3(self.rest_T)
        moved = self._scored_rest is None or np.any(
            np.abs(self._scored_rest.localCoordinates(rest)) > self._rest_threshold
        )
        if moved:
            # iSAM2's own graph: the kept steps, the folded ones as Gaussian factors (removed
            # slots are empty and score nothing).
            self._scored_rest = rest
            cost = self.isam.getFactorsUnsafe().error(self.values)
        else:
            cost = self.cost + new_factors.error(self.values)
        return float(cost) if np.isfinite(cost) else np.inf
