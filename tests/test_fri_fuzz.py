"""Property-based fuzzing of both FRI cores (hypothesis): mutated monitoring datagrams into the gateway, mutated
command datagrams into fri-mock, for 1.15, 2.5 and 2.7 (framed). No exception, every invalid datagram rejected,
no torque from a rejected one. ``bench/bench_fri_fuzz.py`` runs the same properties with many more cases."""

import pytest

from tests import fri_fuzz

CASES = 5000


@pytest.mark.parametrize("target", ["gateway", "fri_mock"])
def test_mutated_datagrams_are_rejected_or_obey_every_limit(target):
    fri_fuzz.run(target, CASES, derandomize=True)


def test_the_mutations_reach_every_kind_and_the_invalid_ones_are_known():
    from hypothesis import HealthCheck, given, settings

    seen: dict[str, set[bool]] = {}

    @settings(max_examples=600, deadline=None, database=None, derandomize=True,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
    @given(fri_fuzz.gateway_case())
    def collect(drawn):
        version, case = drawn
        seen.setdefault(case.how.split()[0], set()).add(case.invalid)

    collect()
    assert set(seen) == set(fri_fuzz.MUTATIONS), sorted(set(fri_fuzz.MUTATIONS) - set(seen))
    assert seen["none"] == {False} and seen["truncate"] == {True} and seen["bitflip"] == {False, True}
