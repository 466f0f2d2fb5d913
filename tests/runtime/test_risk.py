import numpy as np
import pytest

from sotif.planning.objects import PlanningObject
from sotif.runtime.risk import (
    DEGRADED,
    MINIMAL_RISK,
    MINIMAL_RISK_CONDITION,
    NOMINAL,
    PredictedObject,
    RiskConfig,
    RiskTerms,
    Supervisor,
    plan_clearance_risk,
)

DT = 0.033
HALF_L, HALF_W = 2.35, 0.925


def straight_plan(y: float, speed: float = 15.0, steps: int = 30) -> np.ndarray:
    plan = np.zeros((steps, 6))
    plan[:, 0] = speed
    plan[:, 4] = speed * DT * np.arange(steps)
    plan[:, 5] = y
    return plan


def test_noisy_or_aggregation_by_hand():
    terms = RiskTerms(perception=0.5, planning=0.2, clearance=0.3, field=0.1)
    assert terms.inherent == pytest.approx(1 - 0.5 * 0.8)
    assert terms.external == pytest.approx(0.3)
    assert terms.overall == pytest.approx(1 - (1 - 0.6) * (1 - 0.3))


def test_a_plan_that_keeps_d_req_carries_no_external_risk_however_fast_it_closes():
    person = PlanningObject("person", 10.0, -1.0, level=2)          # d_req 1.5 m (high level)
    config = RiskConfig(lookahead_s=2.0, plan_warn_s=2.0, plan_critical_s=0.8)   # the shortfall weighs fully
    evading = plan_clearance_risk(straight_plan(1.5), DT, [PredictedObject(person)], HALF_L, HALF_W, config)
    assert evading.risk == 0.0 and evading.clearance_m == pytest.approx(2.5 - HALF_W)
    assert evading.required_m == pytest.approx(1.5)
    # the same closing speed, 0.6 m less to the side: short of d_req, alongside within plan_critical_s
    close = plan_clearance_risk(straight_plan(0.9), DT, [PredictedObject(person)], HALF_L, HALF_W, config)
    assert close.clearance_m == pytest.approx(1.9 - HALF_W)
    assert close.risk == pytest.approx((1.5 - close.clearance_m) / 1.5)
    assert 0.3 < close.time_s < config.plan_critical_s                # alongside about 0.5 s ahead


def test_the_extent_is_three_sigma_of_the_position_and_moving_objects_are_predicted():
    cov = np.diag([0.5 ** 2, 0.2 ** 2, 1.0, 1.0])
    person = PlanningObject("person", 8.0, -2.5, level=0)           # d_req 0.5 m
    without = plan_clearance_risk(straight_plan(0.0), DT, [PredictedObject(person)], HALF_L, HALF_W)
    spread = plan_clearance_risk(straight_plan(0.0), DT, [PredictedObject(person, cov)], HALF_L, HALF_W)
    assert without.clearance_m - spread.clearance_m == pytest.approx(3 * 0.2)
    # walking into the ego lane at 2 m/s: the clearance closes along the plan
    standing = PlanningObject("person", 8.0, -2.0, level=0)
    assert plan_clearance_risk(straight_plan(0.0), DT, [PredictedObject(standing)], HALF_L, HALF_W).risk == 0.0
    crossing = PlanningObject("person", 8.0, -2.0, heading=np.pi / 2, speed=2.0, level=0, track_id=7)
    risk = plan_clearance_risk(straight_plan(0.0), DT, [PredictedObject(crossing)], HALF_L, HALF_W)
    assert risk.clearance_m < 0 and risk.risk > 0.5 and risk.track_id == 7


def test_urgency_weighs_a_shortfall_by_how_soon_it_comes():
    config = RiskConfig(plan_warn_s=1.5, plan_critical_s=0.5)
    near = PlanningObject("person", 3.0, -1.0, level=0)             # alongside at once
    far = PlanningObject("person", 13.0, -1.0, level=0)             # alongside ~0.8 s on
    plan = straight_plan(0.0)
    r_near = plan_clearance_risk(plan, DT, [PredictedObject(near)], HALF_L, HALF_W, config)
    r_far = plan_clearance_risk(plan, DT, [PredictedObject(far)], HALF_L, HALF_W, config)
    assert r_near.clearance_m == pytest.approx(r_far.clearance_m)
    assert r_near.risk == pytest.approx((0.5 - r_near.clearance_m) / 0.5) and r_far.risk < r_near.risk


def test_degrade_recover_with_hysteresis_and_latched_minimal_risk():
    sup = Supervisor(15.0, RiskConfig(elevated=0.5, too_high=0.9, calm_steps=3, recover_margin=0.1))
    assert sup.step(0.0, RiskTerms(clearance=0.6)).target == DEGRADED
    assert sup.target_speed() == pytest.approx(9.0)
    assert sup.planned_level(0) == 1 and sup.planned_level(2) == 2     # larger fields when degraded
    assert sup.step(0.033, RiskTerms(clearance=0.45)) is None           # below elevated, not below 0.4
    for k in range(2):
        assert sup.step(0.1 * k, RiskTerms()) is None and sup.state == DEGRADED
    transition = sup.step(0.3, RiskTerms())
    assert transition.target == NOMINAL and "for 3 steps" in transition.reason
    assert sup.planned_level(0) == 0
    t = sup.step(0.4, RiskTerms(clearance=0.95))
    assert t.target == MINIMAL_RISK and "predicted clearance" in t.reason
    assert sup.step(0.5, RiskTerms(), speed=3.0) is None and sup.state == MINIMAL_RISK and sup.target_speed() == 0.0
    t = sup.step(0.6, RiskTerms(), speed=0.0)
    assert t.target == MINIMAL_RISK_CONDITION and "standstill" in t.reason
    assert sup.step(0.7, RiskTerms(), speed=0.0) is None and sup.state == MINIMAL_RISK_CONDITION
    assert [x.target for x in sup.transitions] == [DEGRADED, NOMINAL, MINIMAL_RISK, MINIMAL_RISK_CONDITION]


def test_the_chains_own_uncertainty_alone_degrades_but_does_not_stop():
    sup = Supervisor(15.0, RiskConfig(elevated=0.55, too_high=0.85))
    assert sup.step(0.0, RiskTerms(perception=0.95)).target == DEGRADED
    assert sup.step(0.1, RiskTerms(perception=0.95, planning=1.0)) is None and sup.state == DEGRADED
    assert sup.step(0.2, RiskTerms(perception=0.8, clearance=0.6)).target == MINIMAL_RISK


def test_repeated_faults_trigger_the_minimal_risk_manoeuvre():
    sup = Supervisor(15.0, RiskConfig(fault_window_steps=10, faults_for_minimal_risk=3))
    assert sup.step(0.0, RiskTerms(), ["member 2 raised"]) is None
    assert sup.step(0.1, RiskTerms(), ["member 2 raised"]) is None
    transition = sup.step(0.2, RiskTerms(), ["member 2 raised"])
    assert transition.target == MINIMAL_RISK and "member 2 raised" in transition.reason


def test_several_objects_give_the_riskiest_one_alone_and_on_a_tie_the_closest():
    cov = np.diag([0.5 ** 2, 0.3 ** 2, 1.0, 1.0])
    config = RiskConfig(lookahead_s=2.0, plan_warn_s=2.0, plan_critical_s=0.8)
    near = PredictedObject(PlanningObject("person", 12.0, -2.4, level=2, track_id=1), cov)     # short of d_req
    crossing = PredictedObject(PlanningObject("person", 9.0, -3.0, heading=np.pi / 2, speed=2.5, level=1,
                                              track_id=2))
    far = PredictedObject(PlanningObject("car", 30.0, 3.5, level=0, track_id=3))              # clear of d_req
    aside = PredictedObject(PlanningObject("car", 25.0, -4.0, level=0, track_id=4), cov)      # clear, closer
    plan = straight_plan(0.0)

    def alone(item):
        return plan_clearance_risk(plan, DT, [item], HALF_L, HALF_W, config)

    assert alone(crossing).risk > alone(near).risk > 0.0 == alone(far).risk == alone(aside).risk
    assert plan_clearance_risk(plan, DT, [far, near, crossing, aside], HALF_L, HALF_W, config) == alone(crossing)
    assert plan_clearance_risk(plan, DT, [far, near], HALF_L, HALF_W, config) == alone(near)
    # no risk from either: the one that comes closer along the plan
    assert alone(aside).clearance_m < alone(far).clearance_m
    assert plan_clearance_risk(plan, DT, [far, aside], HALF_L, HALF_W, config) == alone(aside)
