"""Scenarios and their closed-loop simulation.

``base`` (the :class:`~sotif.scenario.base.Scenario` protocol), ``registry`` (scenarios by name),
``sanitation`` (the paper's sanitation worker), ``record`` (the typed record of a run that every
stage writes and reads), ``closed_loop`` and ``experiment`` (scripted perception → planner →
plant), ``summary`` and ``plots`` (what a run is summarised and drawn as), ``geometry`` (the
road ↔ ego frame transform).
"""
