"""Shared test configuration: one Hypothesis profile for the whole suite, and the chapter 6
plan as a session fixture (several modules fly it; planning it once saves seconds)."""

import pytest
from hypothesis import settings

import scenarios
from planner.mission import load_mission
from planner.solve import plan as plan_mission

settings.register_profile("coopmav", max_examples=40, deadline=None)
settings.load_profile("coopmav")


@pytest.fixture(scope="session")
def square_swap_plan():
    """The planner's certified solution of the chapter 6 mission (scenarios/square_swap_8):
    8 vehicles swap across a 40 m square, temporal separation E = 1 m between the targets."""
    plan = plan_mission(load_mission(scenarios.path("square_swap_8")))
    assert plan.certified, plan.failures()
    return plan
