"""EnvParams defaults, validation messages, pytree behaviour."""

import dataclasses

import jax
import numpy as np
import pytest

import dronegates_jax as dg


def test_defaults_are_the_papers_nominal_values():
    p = dg.EnvParams().validate()
    np.testing.assert_allclose(p.box_size, [10.0, 5.0, 3.0])
    np.testing.assert_allclose(p.spawn_high, [2.0, 5.0, 3.0])
    np.testing.assert_allclose(p.v_max, [0.15, 0.10, 0.10])
    np.testing.assert_allclose(p.gate_speed, 0.03)
    np.testing.assert_allclose(p.end_x, 9.5)
    # the paper's eq. 15 transition matrix, as PAPER_FILTER keeps it (the default is tuned)
    np.testing.assert_allclose(p.replace(**dg.PAPER_FILTER).imm_transition, [[0.925, 0.075], [0.075, 0.925]])
    assert p.imm_models == ("cv", "ca") and p.imm_prediction == "switching"
    np.testing.assert_allclose([p.reward_gate, p.reward_forward, p.reward_complete, p.penalty_collision,
                                p.penalty_time], [25.0, 0.5, 100.0, -100.0, -0.65])
    assert p.num_gates == 3 and p.obs_mode == "imm"


def test_every_number_is_a_leaf_and_not_weak_typed():
    p = dg.EnvParams().replace(drone_speed_mult=2, gate_speed_mult=1.5)
    leaves = jax.tree.leaves(p)
    numeric = [f for f in dataclasses.fields(p) if f.metadata.get("pytree_node", True)]
    assert {f.name for f in dataclasses.fields(p)} - {f.name for f in numeric} == {
        "obs_mode", "horizon_mode", "imm_models", "imm_prediction"}
    assert len(leaves) == len(numeric) > 30
    for leaf in leaves:
        assert isinstance(leaf, np.ndarray | np.generic) and leaf.dtype == np.float32
    assert p.drone_speed_mult == 2.0


@pytest.mark.parametrize("change,needle", [
    (dict(box_size=(10.0, -5.0, 3.0)), "box_size must be > 0"),
    (dict(gate_radius=0.0), "gate_radius must be > 0"),
    (dict(gate_radius=1.6), "gate_radius=1.6"),
    (dict(gate_x=(3.5, 5.5, 12.0)), "gate_x="),
    (dict(gate_x=(5.5, 3.5)), "must be increasing"),
    (dict(pattern_probs=(0.5, 0.5, 0.5, 0.0, 0.0)), "sum to 1"),
    (dict(pattern_probs=(1.0, 0.0)), "pattern_probs must have shape"),
    (dict(imm_transition=((0.9, 0.2), (0.1, 0.9))), "each row"),
    (dict(meas_dropout=1.0), "meas_dropout"),
    (dict(meas_noise_std=-0.1), "meas_noise_std must be >= 0"),
    (dict(drone_speed_mult=0.0), "drone_speed_mult must be > 0"),
    (dict(spawn_high=(2.0, 6.0, 3.0)), "spawn area"),
    (dict(max_steps=10.5), "whole number"),
    (dict(v_max=(0.15, float("nan"), 0.1)), "finite"),
    (dict(obs_mode="kalman"), "obs_mode='kalman' is unknown"),
])
def test_validate_rejects_nonsense_with_one_line(change, needle):
    with pytest.raises(ValueError) as err:
        dg.EnvParams(**change).validate()
    msg = str(err.value)
    assert needle in msg and "\n" not in msg
