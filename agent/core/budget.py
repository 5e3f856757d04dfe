"""The preference budget: how many queries a run may ask, and what has been spent."""

from __future__ import annotations

from dataclasses import asdict, dataclass

from agent.preferences import Answer


class BudgetExceededError(RuntimeError):
    pass


@dataclass
class PreferenceBudget:
    """Counts queries. A skipped query counts against the budget (someone spent the time on it)
    but is not a label: `labelled` counts the answers that train the reward model."""

    total: int
    asked: int = 0
    answered: int = 0
    labelled: int = 0

    @property
    def remaining(self) -> int:
        return self.total - self.asked

    @property
    def outstanding(self) -> int:
        return self.asked - self.answered

    @property
    def spent(self) -> bool:
        """Every query of the budget was asked and answered."""
        return self.answered_up_to(self.total)

    def answered_up_to(self, count: int) -> bool:
        """`count` queries (or more) were asked, and every one asked was answered."""
        return self.asked >= count and self.outstanding == 0

    def grant(self, wanted: int) -> int:
        """How many of `wanted` queries may be asked now."""
        return max(0, min(wanted, self.remaining))

    def record_asked(self, count: int) -> None:
        if self.asked + count > self.total:
            raise BudgetExceededError(
                f"asking {count} more would exceed the budget of {self.total}"
            )
        self.asked += count

    def record_withdrawn(self, count: int) -> None:
        """Queries withdrawn unanswered (e.g. retired by the labeling service): asked again."""
        if count > self.outstanding:
            raise BudgetExceededError(f"withdrawing {count} of {self.outstanding} outstanding")
        self.asked -= count

    def record_answer(self, answer: Answer) -> None:
        if self.answered >= self.asked:
            raise BudgetExceededError("an answer arrived for a query that was never asked")
        self.answered += 1
        if answer.choice.target is not None:
            self.labelled += 1

    def state_dict(self) -> dict:
        return asdict(self)
