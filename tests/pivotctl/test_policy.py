"""Loading a trained policy and holding it to the observation/action contract it was trained on."""

import dataclasses
from pathlib import Path

import pytest

from pivotctl.policy import ContractError, check_contract, contract_differences, load_policy

EXAMPLE = Path(__file__).parents[2] / "examples" / "policy-position-part1"


@pytest.fixture(scope="module")
def example():
    return load_policy(EXAMPLE)


def test_contracts_differ_in_the_entries_named():
    trained = {"observation": "full", "actuator": "position", "control_dt": 0.01}
    requested = {"observation": "full", "actuator": "torque", "control_dt": 0.02}
    assert contract_differences(trained, requested) == [
        "actuator: trained 'position', requested 'torque'", "control_dt: trained 0.01, requested 0.02"]
    assert contract_differences(trained, dict(trained)) == []


def test_the_policy_fits_its_own_env(example):
    assert check_contract(example, example.spec) == []


def test_another_actuator_is_refused_unless_told_to_go_on(example):
    torque = dataclasses.replace(example.spec, actuator="torque")
    with pytest.raises(ContractError, match="actuator: trained 'position', requested 'torque'.*--ignore-contract"):
        check_contract(example, torque)
    assert len(check_contract(example, torque, go_on=True)) >= 2  # the actuator and the action's meaning


def test_observations_the_network_cannot_take_are_refused_even_when_told_to_go_on(example):
    paper = dataclasses.replace(example.spec, observation="paper")
    with pytest.raises(ContractError, match="cannot be ignored"):
        check_contract(example, paper, go_on=True)
