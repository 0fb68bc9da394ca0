"""The simulated operator: answers the station's prompts at once, as a person at the bench
would, for tests and unattended dry runs. With the simulated bench's fixture actions
(``SimBench.fixture_actions``) the answer also does what the person's hands would."""

from __future__ import annotations

from collections.abc import Mapping

from rig.prompts import Prompt, Prompts


class SimOperator:
    """Answers each prompt with ``answers[key]``, else its first choice (the one that
    confirms); a prompt that wants a typed answer not given here is left unanswered."""

    by = "simulated operator"

    def __init__(self, prompts: Prompts, answers: Mapping[str, str] | None = None) -> None:
        self.prompts = prompts
        self.answers = dict(answers or {})
        self.asked: list[Prompt] = []
        prompts.on_ask(self)

    def __call__(self, prompt: Prompt) -> None:
        self.asked.append(prompt)
        answer = self.answers.get(prompt.key, prompt.choices[0] if prompt.choices else None)
        if answer is not None:
            self.prompts.answer(prompt.id, answer, self.by)
