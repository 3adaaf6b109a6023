"""The split check (``audit_splits``, behind the blocking ``splits_disjoint``) on its boundaries."""

from assets.windows.splits import SplitAudit, SplitConfig, assign_splits, audit_splits


def test_a_clean_assignment_passes():
    eps = [(r, f"{r}/ep{i}") for r in ("ur5", "pepper_arm") for i in range(10)]
    assigned = assign_splits(eps, SplitConfig())
    audit = audit_splits(((u, s["split"]) for u, s in assigned.items()), (u for _, u in eps))
    assert audit == SplitAudit(0, 0, 0, 0) and audit.ok


def test_one_episode_in_two_splits_is_one_overlap():
    pairs = [("a", "train"), ("a", "test"), ("b", "val"), ("b", "val")]  # b twice in the same split: fine
    audit = audit_splits(pairs, ["a", "b"])
    assert (audit.overlap, audit.unassigned, audit.not_kept, audit.unknown_split) == (1, 0, 0, 0)
    assert not audit.ok
    assert audit_splits([("a", "train"), ("a", "val"), ("a", "test")], ["a"]).overlap == 1


def test_a_kept_episode_without_a_split_and_a_split_without_a_kept_episode():
    audit = audit_splits([("a", "train"), ("gone", "test")], ["a", "b"])
    assert (audit.unassigned, audit.not_kept, audit.overlap) == (1, 1, 0) and not audit.ok
    assert audit_splits([], []).ok  # nothing kept, nothing assigned
    assert audit_splits([], ["a"]).unassigned == 1


def test_a_split_outside_train_val_test_is_counted():
    audit = audit_splits([("a", "train"), ("b", "holdout")], ["a", "b"])
    assert audit.unknown_split == 1 and audit.overlap == 0 and not audit.ok
