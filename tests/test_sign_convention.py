"""One sign for the tracking error across the offboard/coordination boundary.

`e_p_enu` means p_d − p ((5.3)) everywhere: the VT law reports it, the agent hands it to the
coordinator unchanged, and (6.5)'s ᾱ reads it as it comes. The physics pins the sign: a
vehicle lagging behind its virtual target must (i) be pushed forward by the VT law and
(ii) slow its virtual target down (γ̈ < 0, §6.3.3, Remark 14). A flip anywhere on the way
makes a lagging vehicle's target speed up, which these tests catch.
"""

from __future__ import annotations

import numpy as np
import pytest

from coordination.coordinator import ConsensusCoordinator
from coordination.law import CoordinationGains, CoordinationLaw, alpha_bar
from coordination.transport import GammaTransport
from offboard.control import ControllerConfig, TargetState, VehicleState, VTController
from offboard.cycle_log import CYCLE_FIELDS

#: Target flying east at 2 m/s, 10 m up; the vehicle is 1 m behind it (west), level.
V_D = np.array([2.0, 0.0, 0.0])
P_D = np.array([10.0, 0.0, 10.0])
LAG = np.array([-1.0, 0.0, 0.0])


def _lagging_command():
    state = VehicleState(P_D + LAG, V_D.copy(), np.eye(3), np.zeros(3), 0.0)
    target = TargetState(P_D, V_D, np.zeros(3), np.zeros(3))
    return VTController(ControllerConfig(mass_kg=1.5)).step(state, target)


def test_the_vt_law_reports_e_p_as_target_minus_vehicle_and_pushes_towards_the_target():
    cmd = _lagging_command()
    np.testing.assert_allclose(cmd.errors.e_p_enu, -LAG, atol=1e-12)  # p_d − p
    np.testing.assert_allclose(cmd.errors.e_v_enu, 0.0, atol=1e-12)
    b3_desired = cmd.R_enu_flu_c[:, 2]
    assert b3_desired[0] > 0.05  # desired thrust axis tilts east, towards the target


def test_the_law_slows_the_target_of_a_vehicle_that_lags_with_the_error_the_vt_law_reports():
    e_p = _lagging_command().errors.e_p_enu
    assert alpha_bar(V_D, e_p, 1.0)[0] > 0.0  # −ᾱ in (6.5): the target decelerates

    law = CoordinationLaw(CoordinationGains(a=1.5, b=3.6, delta=1.0))
    now = [0.0]
    with GammaTransport(1, lambda: now[0]) as transport:
        coord = ConsensusCoordinator(law, transport)
        coord.start(0.0, 0.0)
        now[0] = 0.02
        g = coord.update(0.02, e_p, V_D)  # p_d'(γ) = ṗ_d at γ̇ = 1
        assert g.gamma_ddot < 0.0 and g.gamma_dot < 1.0
        ahead = ConsensusCoordinator(law, transport)
        ahead.start(0.0, 0.0)
        g_ahead = ahead.update(0.02, -e_p, V_D)  # vehicle ahead of its target: speed up
        assert g_ahead.gamma_ddot > 0.0 and g_ahead.gamma_dot > 1.0


def test_the_cycle_log_names_the_errors_with_the_same_meaning():
    assert {"e_p_enu", "e_v_enu", "p_enu", "p_d_enu"} <= set(CYCLE_FIELDS)


@pytest.mark.parametrize("bad", [{"e_p": [0, 0, 0]}, {}])
def test_a_cycle_record_with_other_fields_is_refused(tmp_path, bad):
    from offboard.cycle_log import CycleLog

    log = CycleLog(tmp_path / "c.jsonl")
    with pytest.raises(ValueError, match="cycle record"):
        log.cycle(**bad)
