"""MPCConfig's groups, the flat keywords of earlier releases and the retired switches."""

import dataclasses
import pickle

import pytest

from mpcmerge.exceptions import ConfigError
from mpcmerge.planning.config import (
    FLAT,
    GROUPS,
    RETIRED,
    DecisionConfig,
    MPCConfig,
    RealTimeConfig,
    SafetyConfig,
    SolverConfig,
)
from mpcmerge.planning.registry import make_planner
from mpcmerge.sim.evaluate import run_grid


def test_groups_hold_every_setting_once():
    assert set(GROUPS) == {"solver", "realtime", "decision", "safety"}
    names = [f.name for cls in GROUPS.values() for f in dataclasses.fields(cls)]
    assert len(names) == len(set(names)) == len(FLAT)
    top = {f.name for f in dataclasses.fields(MPCConfig)}
    assert top == {"horizon_steps", "dt_s", "strategy", "weights", *GROUPS}
    assert not set(RETIRED) & (set(FLAT) | top)  # a retired switch is in no group


def test_grouped_construction_and_paper_preset():
    cfg = MPCConfig(
        horizon_steps=50, solver=SolverConfig(eps_abs=1e-4), realtime=RealTimeConfig(deadline_ms=None)
    )
    assert cfg.solver.eps_abs == 1e-4 and cfg.realtime.deadline_ms is None and not cfg.clocked
    assert cfg.safety == SafetyConfig() and cfg.decision == DecisionConfig()
    paper = MPCConfig.paper()
    assert paper.safety.braking == "maximum" and paper.decision.keep_to_cruise is False
    assert MPCConfig.paper(horizon_steps=20).safety.braking == "maximum"
    assert MPCConfig() == MPCConfig() and hash(MPCConfig()) == hash(MPCConfig())
    assert pickle.loads(pickle.dumps(paper)) == paper  # the process pools send configs
    with pytest.raises(ConfigError, match=r"MPCConfig\.solver must be a SolverConfig"):
        MPCConfig(solver=RealTimeConfig())
    with pytest.raises(TypeError, match="unexpected keyword argument 'eps'"):
        MPCConfig(eps=1e-3)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.horizon_steps = 10  # type: ignore[misc]


@pytest.mark.parametrize(
    ("name", "value"),
    [("eps_abs", 1e-4), ("deadline_ms", None), ("yield_gap_m", 2.0), ("braking", "maximum")],
)
def test_a_flat_keyword_warns_and_lands_in_its_group(name, value):
    group = FLAT[name]
    with pytest.warns(
        DeprecationWarning, match=rf"MPCConfig\({group}={GROUPS[group].__name__}\({name}=\.\.\.\)\)"
    ):
        cfg = MPCConfig(**{name: value})
    assert getattr(getattr(cfg, group), name) == value
    assert cfg == MPCConfig(**{group: GROUPS[group](**{name: value})})
    # on top of a group given whole, and through dataclasses.replace
    with pytest.warns(DeprecationWarning, match="is deprecated"):
        both = MPCConfig(solver=SolverConfig(max_iter=7), **{name: value})
    assert both.solver.max_iter == 7 and getattr(getattr(both, group), name) == value
    with pytest.warns(DeprecationWarning, match="is deprecated"):
        again = dataclasses.replace(MPCConfig(horizon_steps=30), **{name: value})
    assert again.horizon_steps == 30 and getattr(getattr(again, group), name) == value
    # the flat attribute reads its group's value, warning
    with pytest.warns(DeprecationWarning, match=rf"MPCConfig\.{group}\.{name}"):
        assert getattr(again, name) == value


def test_a_flat_keyword_is_checked_in_its_group():
    with (
        pytest.warns(DeprecationWarning, match="osqp_share"),
        pytest.raises(ConfigError, match=r"RealTimeConfig\.osqp_share"),
    ):
        MPCConfig(osqp_share=2.0)


@pytest.mark.parametrize("name", sorted(RETIRED))
def test_a_retired_switch_warns_at_its_old_default_and_refuses_any_other_value(name):
    with pytest.warns(DeprecationWarning, match=f"MPCConfig\\({name}=...\\) is no longer a switch"):
        assert MPCConfig(**{name: True}) == MPCConfig()
    with pytest.raises(ConfigError, match=f"{name}=False cannot be set"):
        MPCConfig(**{name: False})
    with pytest.warns(DeprecationWarning, match="no longer a switch"):
        assert getattr(MPCConfig(), name) is True


def test_aia_cruise_cap_still_sets_keep_to_cruise():
    with pytest.warns(DeprecationWarning, match="aia_cruise_cap"):
        assert MPCConfig(aia_cruise_cap=False).decision.keep_to_cruise is False
    assert MPCConfig(aia_cruise_cap=None) == MPCConfig()


def test_removed_options_of_the_p_star_rule_and_the_rear_guard():
    with pytest.raises(ConfigError, match="p\\* rule"):
        DecisionConfig(conflict_probability=None)
    with pytest.warns(DeprecationWarning, match="make_planner\\(rear_guard=...\\)"):
        assert make_planner("mpc", rear_guard=True).config == make_planner("mpc").config
    with pytest.raises(ConfigError, match="rear_guard=False cannot be set"):
        make_planner("mpc", rear_guard=False)
    with pytest.raises(ConfigError, match=r"run_grid\(rear_guard=\.\.\.\)"):
        run_grid(None, ["mpc"], ["none"], [10.0], rear_guard=False)  # refused before any data is read


@pytest.mark.parametrize(
    ("cls", "field", "value"),
    [
        (SolverConfig, "eps_abs", 0.0),
        (SolverConfig, "max_iter", 0),
        (SolverConfig, "check_termination", -1),
        (RealTimeConfig, "deadline_ms", float("nan")),
        (RealTimeConfig, "bounded_solver", "gurobi"),
        (DecisionConfig, "yield_gap_m", -1.0),
        (DecisionConfig, "cruise_time_constant_s", 0.0),
        (SafetyConfig, "braking", "hard"),
        (SafetyConfig, "headway_buffer_m", float("inf")),
        (SafetyConfig, "escalate_slack_m", -0.1),
        (SafetyConfig, "rear_ttc_s", 0.0),
    ],
)
def test_each_group_checks_its_fields(cls, field, value):
    with pytest.raises(ConfigError, match=rf"{cls.__name__}\.{field}"):
        cls(**{field: value})


def test_the_top_level_checks_its_fields():
    with pytest.raises(ConfigError, match=r"MPCConfig\.horizon_steps"):
        MPCConfig(horizon_steps=1)
    with pytest.raises(ConfigError, match=r"MPCConfig\.dt_s"):
        MPCConfig(dt_s=0.0)
