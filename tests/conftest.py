"""Shared test configuration: one Hypothesis profile for the whole suite."""

from hypothesis import settings

settings.register_profile("coopmav", max_examples=40, deadline=None)
settings.load_profile("coopmav")
