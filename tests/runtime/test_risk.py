import pytest

from sotif.runtime.risk import DEGRADED, MINIMAL_RISK, NOMINAL, RiskConfig, RiskTerms, Supervisor, ttc_risk


def test_noisy_or_aggregation_by_hand():
    terms = RiskTerms(perception=0.5, planning=0.2, ttc=0.3, field=0.1)
    assert terms.inherent == pytest.approx(1 - 0.5 * 0.8)
    assert terms.external == pytest.approx(0.3)
    assert terms.overall == pytest.approx(1 - (1 - 0.6) * (1 - 0.3))


def test_ttc_only_counts_objects_in_the_corridor_ahead():
    config = RiskConfig(ttc_warn_s=2.0, ttc_critical_s=1.0, corridor_half_width_m=1.5)
    risk, ttc = ttc_risk(15.0, [(21.0, 0.5, 1.0), (10.0, 3.0, 0.0), (-5.0, 0.0, 0.0)], config)
    assert ttc == pytest.approx(1.5) and risk == pytest.approx(0.5)
    assert ttc_risk(15.0, [(40.0, 0.0, 0.0)], config)[0] == 0.0
    assert ttc_risk(15.0, [(5.0, 0.0, 0.0)], config)[0] == 1.0
    assert ttc_risk(15.0, [(10.0, 3.0, 0.0)], config) == (0.0, float("inf"))


def test_degrade_recover_with_hysteresis_and_latched_minimal_risk():
    sup = Supervisor(15.0, RiskConfig(elevated=0.5, too_high=0.9, calm_steps=3))
    assert sup.step(0.0, RiskTerms(ttc=0.6)).target == DEGRADED
    assert sup.target_speed() == pytest.approx(9.0)
    for k in range(2):
        assert sup.step(0.1 * k, RiskTerms()) is None and sup.state == DEGRADED
    assert sup.step(0.3, RiskTerms()).target == NOMINAL
    t = sup.step(0.4, RiskTerms(ttc=0.95))
    assert t.target == MINIMAL_RISK and "time to collision" in t.reason
    assert sup.step(0.5, RiskTerms()) is None and sup.state == MINIMAL_RISK and sup.target_speed() == 0.0
    assert [x.target for x in sup.transitions] == [DEGRADED, NOMINAL, MINIMAL_RISK]


def test_repeated_faults_trigger_the_minimal_risk_manoeuvre():
    sup = Supervisor(15.0, RiskConfig(fault_window_steps=10, faults_for_minimal_risk=3))
    assert sup.step(0.0, RiskTerms(), ["member 2 raised"]) is None
    assert sup.step(0.1, RiskTerms(), ["member 2 raised"]) is None
    transition = sup.step(0.2, RiskTerms(), ["member 2 raised"])
    assert transition.target == MINIMAL_RISK and "member 2 raised" in transition.reason
