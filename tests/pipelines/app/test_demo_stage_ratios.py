"""The per-episode stage ratios of benchmarks/demo_stages.py --compare (issue #22's linearity goal)."""

import pytest

from benchmarks.demo_stages import fastest_by_stage, per_episode_ratios


def test_per_episode_ratio_is_linear_at_one_and_judged_on_its_boundary():
    small = {"whole demo": 100.0, "generation": 40.0, "policies": 20.0, "tiny_step": 0.5}
    # 5x the episodes: linear is 5x the seconds
    paper = {"whole demo": 550.0, "generation": 240.0, "policies": 100.0, "tiny_step": 4.5, "only_here": 7.0}
    rows = {r["stage"]: r for r in per_episode_ratios(small, 200, paper, 1000)}
    assert rows["whole demo"]["ratio"] == pytest.approx(1.1) and rows["whole demo"]["ok"] is True  # on the goal
    assert rows["generation"]["ratio"] == pytest.approx(1.2) and rows["generation"]["ok"] is True  # on the goal
    assert rows["policies"]["ratio"] == pytest.approx(1.0) and rows["policies"]["ok"] is True
    assert (
        rows["tiny_step"]["ratio"] == pytest.approx(1.8) and rows["tiny_step"]["judged"] is False
    )  # under 5 s in both
    assert rows["only_here"]["ratio"] is None and rows["only_here"]["judged"] is False
    over = {r["stage"]: r for r in per_episode_ratios(small, 200, {**paper, "whole demo": 551.0}, 1000)}
    assert over["whole demo"]["ok"] is False  # just past 1.1
    assert list(rows)[0] == "whole demo"


def test_comparing_needs_episodes_in_both():
    with pytest.raises(ValueError, match="need recorded episodes"):
        per_episode_ratios({"whole demo": 1.0}, 0, {"whole demo": 1.0}, 10)


def test_repeated_demos_are_judged_on_each_stages_fastest_run():
    runs = [({"whole demo": 100.0, "policies": 30.0}, 210), ({"whole demo": 90.0, "policies": 33.0, "extra": 2.0}, 210)]
    fastest, n = fastest_by_stage(runs)
    assert n == 210
    assert fastest == {"whole demo": 90.0, "policies": 30.0, "extra": 2.0}  # per stage, not the fastest run's stages
    one, _ = fastest_by_stage(runs[:1])
    assert one == runs[0][0]


def test_repeated_demos_of_one_profile_must_record_the_same_episodes():
    with pytest.raises(ValueError, match=r"different episode counts \[209, 210\]"):
        fastest_by_stage([({"whole demo": 1.0}, 210), ({"whole demo": 1.0}, 209)])
    with pytest.raises(ValueError, match="no demo runs"):
        fastest_by_stage([])
