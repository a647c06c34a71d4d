import dataclasses

import pytest

from jaxfml import presets
from jaxfml.cfd import ConfigError
from jaxfml.cfd.config import min_cells_per_d


@pytest.mark.parametrize("re", presets.type2_reynolds("quick"))
def test_closed_loop_grid_resolves_each_type2_re(re):
    cfg = presets.closed_loop_cfd("quick", re)
    assert cfg.cells_per_d >= min_cells_per_d(re) and cfg.re_min <= re <= cfg.re_max
    # The preset's own mesh (26 fine cells/D, resolved to Re = 1877) at every Type-II Re.
    assert dataclasses.replace(cfg, re_max=500.0) == presets.cfd_config("quick")


def test_closed_loop_grid_of_re_1000():
    """quick runs Re = 1000 on its own stretched mesh with the Re range widened, a uniform
    mesh that does not resolve Re moves to the next uniform grid, and paper runs every Re
    on the default stretched mesh."""
    assert presets.closed_loop_cfd("quick", 1000.0) == dataclasses.replace(
        presets.cfd_config("quick"), re_max=1000.0)
    assert presets.closed_loop_cfd("quick", 1000.0).stretch > 1.0
    assert presets.closed_loop_cfd("quick", 1000.0, cells_per_d=36) == presets.stretched_cfd(
        36, re_max=1000.0)
    assert presets.closed_loop_cfd("paper", 300.0) == presets.cfd_config("paper")
    assert presets.closed_loop_cfd("paper", 1000.0) == presets.DEFAULT_GRID
    with pytest.raises(ConfigError, match="tiny"):
        presets.closed_loop_cfd("tiny", 1000.0)


def test_q_max_changes_config_key_and_folder_name():
    base, strong = presets.data_config("quick", "fml1"), presets.data_config("quick", "fml1",
                                                                             q_max=0.12)
    assert strong.cfd.q_max == 0.12 and strong.key() != base.key()
    assert presets.run_name("quick", "fml1") == "fml1_quick"
    assert presets.run_name("quick", "fml1", 0.12) == "fml1_quick_q0.12"
    with pytest.raises(ConfigError, match="q_max"):
        presets.cfd_config("quick", q_max=0.9)


def test_shipped_assets_are_found():
    assert (presets.assets("quick") / "fml" / "fml1_quick" / "model.json").exists()
    with pytest.raises(ConfigError, match="no shipped models"):
        presets.assets("paper")


def test_resolution_override_is_used_at_every_re_or_refused():
    assert presets.closed_loop_cfd("quick", 300.0, cells_per_d=36).cells_per_d == 36
    assert presets.run_name("quick", "fml1", 0.12, 36) == "fml1_quick_c36_q0.12"
    with pytest.raises(ConfigError, match="does not resolve"):
        presets.closed_loop_cfd("tiny", 1000.0, cells_per_d=10)


def test_simulate_reads_the_pipeline_presets_and_named_cases():
    """One registry: the simulate grid of a preset is the pipeline's, and the confined
    channel is a named case, not a preset."""
    from jaxfml.cli import main

    assert presets.case_config("channel").geometry == "channel"
    assert presets.case_config("channel", cells_per_d=40).cells_per_d == 40
    with pytest.raises(ConfigError, match="unknown case"):
        presets.case_config("box")
    with pytest.raises(SystemExit):
        main(["simulate", "--preset", "channel"])


def test_quick_policies_observe_the_papers_state_of_a_longer_history():
    from jaxfml.fml.model import FML1, FML2

    for model, paper in (("fml1", FML1), ("fml2", FML2)):
        kept = presets.fml_config("quick", model).n_m
        memory = presets.ppo_config("quick", model).memory
        assert memory == paper.n_m < kept
        assert presets.fml_config("paper", model) == paper
        assert presets.ppo_config("paper", model).memory is None


def test_sweep_window_scores_fml1_like_the_cfd_and_keeps_fml2_at_200_steps():
    from jaxfml.cfd.config import QOI_DT

    length, last = presets.sweep_window("quick", "fml1")
    t_end = presets.closed_loop_t_end("quick")
    assert length * QOI_DT == pytest.approx(t_end) and last * QOI_DT == pytest.approx(t_end / 2)
    assert presets.sweep_window("paper", "fml1") == (length, last)
    for preset in presets.PRESETS:
        assert presets.sweep_window(preset, "fml2") == (200, None)
    assert presets.sweep_window("tiny", "fml1") == (200, None)
