"""Fuzzing every bus input of the controller, trajectory generator, FT estimator and gateways (hypothesis).

Each target is one input key: batches of payloads (valid with extreme values, or mutated: see
``tests/fuzz_inputs.py``) go in by put and by confirming get on the in-process bus, one lockstep step after each
batch. Every input must be rejected with an event or accepted (saturations as warnings), nothing may raise out
of a handler, the loop must keep stepping with finite states and bounded torques, and afterwards the
controller's effective config must be the fold of the accepted updates. Derandomised, so CI runs the same cases
every time; ``bench/bench_fuzz.py`` runs the same targets with many more cases and a fresh seed.
"""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.fuzz_inputs import INPUTS, FuzzStack, Outcome, payloads

#: Inputs per hypothesis example (a batch between two steps) and examples per target: 5 000 cases per target.
BATCH = 10
EXAMPLES = 500


def fuzz(rel: str, examples: int, batch: int, **settings_kw) -> Outcome:
    """Run ``examples`` batches of ``batch`` fuzzed inputs on ``rel`` through a fresh ``FuzzStack``."""
    stack = FuzzStack()
    outcome = Outcome()
    message_type = INPUTS[rel]

    @settings(max_examples=examples, deadline=None, database=None, print_blob=True,
              suppress_health_check=list(HealthCheck), **settings_kw)
    @given(st.lists(st.tuples(payloads(message_type), st.booleans()), min_size=batch, max_size=batch))
    def run(cases):
        for payload, by_get in cases:
            stack.send(rel, payload, by_get, outcome)
        stack.step(outcome)
        assert not outcome.failures, "\n".join(outcome.failures[:5])

    try:
        run()
        stack.check_config(outcome)
    finally:
        stack.close()
    return outcome


@pytest.mark.parametrize("rel", sorted(INPUTS))
def test_every_input_is_rejected_with_a_reason_or_applied_and_nothing_raises(rel):
    outcome = fuzz(rel, EXAMPLES, BATCH, derandomize=True)
    assert outcome.failures == []
    assert outcome.cases >= EXAMPLES * BATCH
    # The generator reaches both sides of the contract on every key.
    assert outcome.rejected > outcome.cases // 10
    assert outcome.accepted + outcome.saturated > 0 or rel == "gateway/resume"
