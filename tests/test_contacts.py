"""Foot contacts on real walking, running and standing clips."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from flowcore.motion.contacts import foot_contacts
from flowcore.motion.loading import load_motion

torch.set_num_threads(1)


def _summary(c: np.ndarray) -> dict:
    left, right = c[:, 0] | c[:, 1], c[:, 2] | c[:, 3]
    single = np.where(left & ~right, 1, np.where(right & ~left, 2, 0))
    s = single[single > 0]
    return {"none": float((~left & ~right).mean()), "both": float((left & right).mean()),
            "left": float(left.mean()), "right": float(right.mean()),
            "switches": int(np.sum(s[1:] != s[:-1])), "all4": float(c.all(axis=1).mean())}


@pytest.fixture(scope="module")
def walks(bandai_files: list[Path]) -> list[Path]:
    files = [f for f in bandai_files if "_walk_" in f.name]
    styles = sorted({f.name.split("_")[2] for f in files})
    return [next(f for f in files if f.name.split("_")[2] == s) for s in styles]  # one walk per style


def test_walking_contacts_alternate(walks: list[Path]) -> None:
    assert len(walks) >= 5
    for path in walks:
        m = load_motion(path, topology="flowreel22")
        s = _summary(m.contacts)
        seconds = m.duration
        # a walk: feet alternate about every half second, flight (no foot down) is rare, some double support
        assert s["switches"] >= max(4, int(1.0 * seconds)), (path.name, s)
        assert s["none"] < 0.03, (path.name, s)
        assert 0.0 < s["both"] < 0.4, (path.name, s)
        assert 0.35 < s["left"] < 0.8 and 0.35 < s["right"] < 0.8, (path.name, s)


def test_running_has_flight_and_standing_is_grounded(bandai_files: list[Path], data_root: Path) -> None:
    run = next(f for f in bandai_files if "_run_normal_" in f.name)
    s = _summary(load_motion(run, topology="flowreel22").contacts)
    assert s["none"] > 0.2 and s["both"] < 0.05 and s["switches"] >= 4, s
    for char in ("Aj", "Vampire_m"):
        idle = load_motion(data_root / "mixamo" / char / "Ready Idle.bvh.gz", topology="flowreel22")
        assert _summary(idle.contacts)["all4"] > 0.95
    # Bandai "raise up both hands": the feet stay planted
    raise_up = next(f for f in bandai_files if "_raise-up-both-hands_normal_" in f.name)
    assert _summary(load_motion(raise_up, topology="flowreel22").contacts)["both"] > 0.95


def test_contacts_invariant_to_scale_and_floor(walks: list[Path]) -> None:
    m = load_motion(walks[0], topology="flowreel22")
    pos = m.positions()
    base = foot_contacts(pos, m.skeleton, m.fps)
    # a character twice as big doing the same motion: thresholds scale with height
    big = foot_contacts(2.0 * pos, m.skeleton.scaled(2.0), m.fps)
    assert (big == base).mean() > 0.995
    # a clip floating 10 cm above y = 0: the floor is estimated from the clip
    assert np.array_equal(foot_contacts(pos + [0.0, 10.0, 0.0], m.skeleton, m.fps), base)
    # the frame rate does not change what is a contact (speeds are in cm/s)
    half = foot_contacts(pos[::2], m.skeleton, m.fps / 2)
    assert (half == base[::2]).mean() > 0.95
    # a foot lifted 20 cm is not in contact
    lifted = pos.copy()
    lifted[:, m.skeleton.index("LeftFoot"), 1] += 20.0
    assert not foot_contacts(lifted, m.skeleton, m.fps)[:, 0].any()
    assert foot_contacts(pos[:0], m.skeleton, m.fps).shape == (0, 4)
