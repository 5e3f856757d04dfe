import math

import numpy as np
import pytest

from agent.errors import ConfigError
from agent.preferences import Choice, OracleSegments
from agent.teachers import (
    TEACHERS,
    ScriptedTeacher,
    TeacherConfig,
    discounted_return,
    make_teacher,
)

LENGTH = 5


def _pair(first_return: float, second_return: float, length: int = LENGTH) -> OracleSegments:
    """A pair whose segments have the given undiscounted returns, spread evenly over the steps."""
    return OracleSegments(
        first_rewards=np.full(length, first_return / length),
        second_rewards=np.full(length, second_return / length),
    )


def _random_pair(rng: np.random.Generator, low: float, high: float) -> OracleSegments:
    """A pair with uneven per-step rewards whose returns are uniform in [low, high]."""
    rewards = []
    for _ in range(2):
        weights = rng.dirichlet(np.ones(LENGTH))
        rewards.append(weights * rng.uniform(low, high))
    return OracleSegments(first_rewards=rewards[0], second_rewards=rewards[1])


def _choices(teacher: ScriptedTeacher, pairs: list[OracleSegments]) -> list[Choice]:
    return [a.choice for a in teacher.answer_many(list(enumerate(pairs)))]


def _within_3se(rate: float, p: float, n: int) -> bool:
    return abs(rate - p) <= 3 * math.sqrt(p * (1 - p) / n)


def test_presets_have_bpref_values():
    expected = {
        "oracle": TeacherConfig(),
        "noisy": TeacherConfig(beta=1.0),
        "myopic": TeacherConfig(gamma=0.9),
        "mistake": TeacherConfig(eps_mistake=0.1),
        "skip": TeacherConfig(skip_fraction=0.1),
        "equal": TeacherConfig(equal_fraction=0.1),
    }
    assert expected == TEACHERS
    oracle = TEACHERS["oracle"]
    assert math.isinf(oracle.beta) and oracle.beta > 0
    assert (oracle.gamma, oracle.eps_mistake) == (1.0, 0.0)
    assert (oracle.skip_fraction, oracle.equal_fraction) == (0.0, 0.0)


def test_oracle_prefers_higher_return_in_either_position():
    teacher = make_teacher("oracle", seed=0)
    assert teacher.answer(7, _pair(3.0, 1.0)).choice is Choice.FIRST
    assert teacher.answer(8, _pair(1.0, 3.0)).choice is Choice.SECOND
    assert teacher.answer(9, _pair(-5.0, -2.0)).choice is Choice.SECOND
    answer = teacher.answer(42, _pair(0.0, 1.0))
    assert answer.query_id == 42
    assert answer.choice.target == 1.0


def test_oracle_follows_sum_not_peak_reward():
    # first: one big step (sum 4); second: many small steps (sum 5)
    pair = OracleSegments(first_rewards=np.array([4.0, 0, 0, 0]), second_rewards=np.ones(4) * 1.25)
    assert make_teacher("oracle", seed=0).answer(0, pair).choice is Choice.SECOND


def test_exact_tie_is_first_unless_equal_answers_are_on():
    tie = _pair(2.0, 2.0)
    assert make_teacher("oracle", seed=0).answer(0, tie).choice is Choice.FIRST
    # A zero scale makes the equal threshold 0, so only the tie rule can give EQUAL.
    equal = make_teacher("equal", seed=0)
    equal.calibrate(np.zeros(3))
    assert equal.answer(0, tie).choice is Choice.EQUAL
    assert equal.answer(1, _pair(2.0, 2.5)).choice is Choice.SECOND


def test_mistake_flip_rate_matches_setting():
    n = 4000
    rng = np.random.default_rng(1)
    second_better = rng.random(n) < 0.5
    pairs = [_pair(1.0, 10.0) if s else _pair(10.0, 1.0) for s in second_better]
    choices = _choices(make_teacher("mistake", seed=0), pairs)
    correct = [Choice.SECOND if s else Choice.FIRST for s in second_better]
    assert set(choices) <= {Choice.FIRST, Choice.SECOND}
    flip_rate = np.mean([c is not k for c, k in zip(choices, correct, strict=True)])
    assert _within_3se(flip_rate, 0.1, n), flip_rate


@pytest.mark.parametrize(("beta", "d"), [(1.0, 0.5), (1.0, 2.0), (1.0, -1.0), (3.0, 0.5)])
def test_noisy_answer_probability_is_sigmoid_of_return_gap(beta, d):
    n = 4000
    teacher = make_teacher("noisy", seed=11, beta=beta)
    pairs = [_pair(1.0, 1.0 + d)] * n
    choices = _choices(teacher, pairs)
    assert set(choices) <= {Choice.FIRST, Choice.SECOND}
    rate = np.mean([c is Choice.SECOND for c in choices])
    p = 1.0 / (1.0 + math.exp(-beta * d))
    assert _within_3se(rate, p, n), (rate, p)


def test_calibrate_uses_mean_absolute_return():
    teacher = make_teacher("skip", seed=0)
    assert teacher.return_scale is None
    teacher.calibrate(np.array([-10.0, -30.0]))
    assert teacher.return_scale == pytest.approx(20.0)
    teacher.calibrate(np.array([[10.0], [30.0], [50.0]]))
    assert teacher.return_scale == pytest.approx(30.0)
    teacher.calibrate(np.array([-10.0, 30.0]))  # mean of |returns|, not |mean|
    assert teacher.return_scale == pytest.approx(20.0)


def test_skip_teacher_skips_exactly_pairs_below_threshold():
    teacher = make_teacher("skip", seed=0)
    teacher.calibrate(np.array([10.0, 30.0]))  # scale 20, threshold 2
    rng = np.random.default_rng(5)
    pairs = [_random_pair(rng, 0.0, 6.0) for _ in range(500)]
    choices = _choices(teacher, pairs)
    sums = [(p.first_rewards.sum(), p.second_rewards.sum()) for p in pairs]
    expected_skip = [max(a, b) < 2.0 for a, b in sums]
    assert 50 < sum(expected_skip) < 450  # both kinds present
    for choice, skip, (a, b) in zip(choices, expected_skip, sums, strict=True):
        if skip:
            assert choice is Choice.SKIP
        else:
            assert choice is (Choice.SECOND if b > a else Choice.FIRST)


def test_equal_teacher_answers_equal_exactly_for_close_pairs():
    teacher = make_teacher("equal", seed=0)
    teacher.calibrate(np.array([-10.0, -30.0]))  # scale 20, threshold 2 (negative rewards)
    rng = np.random.default_rng(6)
    pairs = [_random_pair(rng, -8.0, 0.0) for _ in range(500)]
    choices = _choices(teacher, pairs)
    sums = [(p.first_rewards.sum(), p.second_rewards.sum()) for p in pairs]
    expected_equal = [abs(a - b) < 2.0 for a, b in sums]
    assert 50 < sum(expected_equal) < 450
    for choice, equal, (a, b) in zip(choices, expected_equal, sums, strict=True):
        if equal:
            assert choice is Choice.EQUAL
        else:
            assert choice is (Choice.SECOND if b > a else Choice.FIRST)


def test_skip_and_equal_come_before_choice_and_mistake():
    teacher = ScriptedTeacher(
        TeacherConfig(eps_mistake=1.0, skip_fraction=0.1, equal_fraction=0.1),
        seed=0,
        return_scale=20.0,
    )
    assert teacher.answer(0, _pair(1.0, 1.5)).choice is Choice.SKIP  # also within equal margin
    assert teacher.answer(1, _pair(5.0, 6.0)).choice is Choice.EQUAL  # never flipped
    assert teacher.answer(2, _pair(5.0, 9.0)).choice is Choice.FIRST  # always flipped


def test_thresholds_use_undiscounted_returns():
    # undiscounted sums 3 and 3.5 are within the equal margin 1; discounted they are far apart
    first = np.array([3.0, 0.0, 0.0, 0.0])
    second = np.array([0.0, 0.0, 0.0, 3.5])
    teacher = make_teacher("equal", seed=0, gamma=0.5)
    teacher.calibrate(np.array([10.0]))
    assert teacher.answer(0, OracleSegments(first, second)).choice is Choice.EQUAL


def test_discounted_return_weights_last_step_most():
    assert discounted_return(np.array([1.0, 2.0, 3.0]), 0.5) == pytest.approx(4.25)
    assert discounted_return(np.array([1.0, 2.0, 3.0])) == pytest.approx(6.0)


def test_myopic_teacher_follows_discounted_returns():
    length = 10
    early = np.zeros(length)
    early[0] = 1.0  # sum 1.0, discounted 0.9**9 ≈ 0.387
    late = np.zeros(length)
    late[-1] = 0.5  # sum 0.5, discounted 0.5
    assert early.sum() > late.sum()
    assert discounted_return(early, 0.9) < discounted_return(late, 0.9)
    myopic = make_teacher("myopic", seed=0)
    oracle = make_teacher("oracle", seed=0)
    assert myopic.answer(0, OracleSegments(early, late)).choice is Choice.SECOND
    assert myopic.answer(1, OracleSegments(late, early)).choice is Choice.FIRST
    assert oracle.answer(0, OracleSegments(early, late)).choice is Choice.FIRST
    assert oracle.answer(1, OracleSegments(late, early)).choice is Choice.SECOND


def test_same_seed_same_answers_different_seed_different_answers():
    pairs = [_pair(1.0, 1.0 + d) for d in np.linspace(-1.0, 1.0, 200)]
    a = _choices(make_teacher("noisy", seed=4), pairs)
    b = _choices(make_teacher("noisy", seed=4), pairs)
    c = _choices(make_teacher("noisy", seed=5), pairs)
    assert a == b
    assert a != c


def test_answer_many_equals_answering_one_by_one():
    items = [(i, _pair(1.0, 1.0 + d)) for i, d in enumerate(np.linspace(-2.0, 2.0, 50))]
    batched = make_teacher("mistake", seed=9, beta=1.0).answer_many(items)
    single = make_teacher("mistake", seed=9, beta=1.0)
    assert batched == [single.answer(i, o) for i, o in items]
    assert [a.query_id for a in batched] == list(range(50))


@pytest.mark.parametrize("name", ["skip", "equal"])
def test_uncalibrated_threshold_teacher_raises(name):
    teacher = make_teacher(name, seed=0)
    with pytest.raises(RuntimeError, match="calibrate"):
        teacher.answer(0, _pair(1.0, 2.0))
    # switched off, no scale is needed
    off = make_teacher(name, seed=0, skip_fraction=0.0, equal_fraction=0.0)
    assert off.answer(0, _pair(1.0, 2.0)).choice is Choice.SECOND


def test_unknown_teacher_name_lists_valid_names():
    with pytest.raises(ConfigError, match="unknown teacher 'stoc'") as err:
        make_teacher("stoc", seed=0)
    for name in TEACHERS:
        assert name in str(err.value)


def test_overrides_replace_fields_and_reject_unknown_ones():
    teacher = make_teacher("noisy", seed=0, beta=2.0, gamma=0.5)
    assert teacher.config == TeacherConfig(beta=2.0, gamma=0.5)
    assert TEACHERS["noisy"].beta == 1.0  # the preset is untouched
    with pytest.raises(ConfigError, match="teacher setting 'temperature'") as err:
        make_teacher("oracle", seed=0, temperature=1.0)
    assert "eps_mistake" in str(err.value)


@pytest.mark.parametrize(
    "bad",
    [
        {"beta": -1.0},
        {"beta": math.nan},
        {"gamma": 0.0},
        {"gamma": 1.1},
        {"eps_mistake": 1.5},
        {"skip_fraction": -0.1},
        {"equal_fraction": math.inf},
    ],
)
def test_invalid_settings_raise_config_error(bad):
    with pytest.raises(ConfigError):
        make_teacher("oracle", seed=0, **bad)
