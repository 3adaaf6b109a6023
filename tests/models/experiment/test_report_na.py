"""Tables say "n/a" where a row has no value or a single seed, never 0.0."""

from models.experiment.reports import comparison_table


def test_missing_values_and_single_seed_read_n_a():
    values = {"A": {"target/ape": {0: 0.5, 1: 0.7}, "target/rcs": {}}, "B": {"target/ape": {0: 0.25}}}
    _, rows, cells = comparison_table(values, ["target/ape", "target/rcs"])
    assert rows[0][1] == "0.600 ± 0.141"
    assert rows[0][2] == "n/a"
    assert rows[1][1] == "0.250 ± n/a" and rows[1][2] == "n/a"
    assert cells["B"]["target/ape"].n == 1
