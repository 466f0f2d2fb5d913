"""Scenarios by name: what ``sotif simulate``/``sotif run --scenario`` and a config file name.

A scenario class (see :class:`sotif.scenario.base.Scenario`) is registered under its ``name``; its
parameters are its dataclass fields, so a config layer builds any scenario from a name and a
mapping (:func:`build_scenario`) and lists its parameters with :func:`scenario_params`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from sotif.errors import InputError
from sotif.scenario.base import Scenario
from sotif.scenario.sanitation import SanitationScenario

_SCENARIOS: dict[str, type] = {}


def register(cls: type) -> type:
    """Register a scenario class under its ``name`` (usable as a class decorator)."""
    name = getattr(cls, "name", "")
    if not name:
        raise ValueError(f"{cls.__name__} has no scenario name")
    if _SCENARIOS.get(name, cls) is not cls:
        raise ValueError(f"scenario {name!r} is already registered ({_SCENARIOS[name].__name__})")
    _SCENARIOS[name] = cls
    return cls


def scenario_names() -> tuple[str, ...]:
    return tuple(_SCENARIOS)


def get_scenario(name: str) -> type:
    """The scenario class registered as ``name``."""
    try:
        return _SCENARIOS[name]
    except KeyError:
        raise InputError(f"unknown scenario {name!r} (expected one of {', '.join(_SCENARIOS)})") from None


def scenario_params(name: str) -> dict[str, Any]:
    """The parameters of scenario ``name``, at their defaults (JSON values)."""
    return build_scenario(name).params()


def build_scenario(name: str, values: Mapping[str, Any] | None = None, source: str = "scenario config") -> Scenario:
    """Scenario ``name`` with ``values`` overriding its defaults (validated; InputError names ``source``)."""
    return get_scenario(name).from_mapping(values or {}, source=source)


register(SanitationScenario)
DEFAULT_SCENARIO = SanitationScenario.name
