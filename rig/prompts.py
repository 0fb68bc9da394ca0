"""Operator prompts: a procedure asks a person something and waits for the answer.

A procedure calls ``ctx.ask(message, choices, key=…)`` (rig.runner); the run's thread
posts the question here and waits, up to a timeout, until someone answers — the terminal
(`rig eol`), the operator page or the API (`rig serve`), or in tests and dry runs the
simulated operator (rig.sim.operator.SimOperator). Whoever shows the question learns of it from the
``prompt`` event the runner emits (and from ``Prompts.pending``); an answer from any
thread goes through ``Prompts.answer``, which checks it against the choices (or the
pattern of a typed answer) before the run sees it.

The first choice is the one that confirms ("done", "confirm"): a fixture action of the
simulated bench (``SimBench.fixture_actions``) keyed by the prompt's ``key`` runs when a
prompt is answered with it, as the operator's hands would on the real station.
"""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from rig.errors import Aborted, BadInput, quoted

KEY_PATTERN = re.compile(r"[a-z0-9][a-z0-9-]{0,63}")


class PromptTimeout(Aborted):
    """Nobody answered in time: the run is aborted (the stand is stopped, nothing written)."""


@dataclass(frozen=True)
class Prompt:
    """A question to the operator. ``choices``: the answers offered (buttons); none: a
    typed answer, which must match ``pattern`` in full."""

    id: str  # unique in the run: "1", "2", …
    key: str  # what is asked, stable across runs: "seat-probe", "scan-serial"
    message: str
    choices: tuple[str, ...] = ()
    pattern: str | None = None
    placeholder: str | None = None  # what a typed answer looks like: "PR-nnnnnn"
    timeout_s: float | None = None  # None: wait until answered or aborted

    def __post_init__(self) -> None:
        if not KEY_PATTERN.fullmatch(self.key):
            raise ValueError(f"prompt key {self.key!r}: lower-case words joined by '-'")
        if not self.choices and self.pattern is None:
            raise ValueError("a prompt offers choices or asks for a typed answer (pattern)")

    def to_dict(self) -> dict[str, Any]:
        return {
            "id": self.id, "key": self.key, "message": self.message,
            "choices": list(self.choices), "pattern": self.pattern,
            "placeholder": self.placeholder, "timeout_s": self.timeout_s,
        }

    def check(self, answer: Any) -> str:
        """The answer as the procedure gets it, or BadInput saying what is expected."""
        if not isinstance(answer, str):
            raise BadInput(f"answer to prompt {self.id}: expected text, got {quoted(answer)}")
        if self.choices:
            if answer not in self.choices:
                raise BadInput(
                    f"answer to prompt {self.id}: {quoted(answer)} is not one of "
                    f"{', '.join(self.choices)}"
                )
            return answer
        text = answer.strip()
        assert self.pattern is not None
        if not re.fullmatch(self.pattern, text):
            what = self.placeholder or f"the pattern {self.pattern}"
            raise BadInput(f"answer to prompt {self.id}: {quoted(text)} does not look like {what}")
        return text


@dataclass
class _Waiting:
    prompt: Prompt
    answered: threading.Event = field(default_factory=threading.Event)
    answer: str | None = None
    by: str | None = None
    account: str | None = None  # the answerer's account (rig.people), when they have one


AskListener = Callable[[Prompt], None]  # told of each question as it is asked
AnswerHook = Callable[[Prompt, str], None]  # runs on the run's thread once it is answered


class Prompts:
    """The questions of the runs of one front end (a `rig eol`, a daemon's run)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._waiting: dict[str, _Waiting] = {}
        self._count = 0
        self._listeners: list[AskListener] = []
        self._hooks: list[AnswerHook] = []

    def on_ask(self, listener: AskListener) -> None:
        self._listeners.append(listener)

    def on_answer(self, hook: AnswerHook) -> None:
        self._hooks.append(hook)

    def next_id(self) -> str:
        with self._lock:
            self._count += 1
            return str(self._count)

    def pending(self) -> Prompt | None:
        """The question waiting for an answer (not one answered a moment ago)."""
        with self._lock:
            return next(
                (w.prompt for w in self._waiting.values() if not w.answered.is_set()), None
            )

    def answer(self, prompt_id: str, answer: Any, by: str, account: str | None = None) -> str:
        """Answer a waiting prompt (from any thread), by a person (and their account).
        Refused (BadInput) when no such prompt waits or the answer is not one it takes."""
        with self._lock:
            waiting = self._waiting.get(prompt_id)
            if waiting is None or waiting.answered.is_set():
                raise BadInput(f"no prompt {quoted(prompt_id)} is waiting for an answer")
            waiting.answer = waiting.prompt.check(answer)
            waiting.by, waiting.account = by, account
            waiting.answered.set()
            return waiting.answer

    def wait(
        self, prompt: Prompt, cancel: threading.Event, on_posted: Callable[[], None]
    ) -> tuple[str, str, str | None]:
        """Post ``prompt`` and wait for its answer: (answer, who, their account).
        ``on_posted`` runs once it can be answered (the runner emits the event there).
        Raises Aborted when the run is cancelled, PromptTimeout when nobody answers in
        time."""
        waiting = _Waiting(prompt)
        with self._lock:
            self._waiting[prompt.id] = waiting
        try:
            on_posted()
            for listener in self._listeners:
                listener(prompt)
            deadline = None if prompt.timeout_s is None else time.monotonic() + prompt.timeout_s
            while not waiting.answered.wait(0.05):
                if cancel.is_set():
                    raise Aborted(f"run aborted while waiting for the answer to: {prompt.message}")
                if deadline is not None and time.monotonic() >= deadline:
                    raise PromptTimeout(
                        f"no answer within {prompt.timeout_s:g} s to: {prompt.message}"
                    )
        finally:
            with self._lock:
                self._waiting.pop(prompt.id, None)
        assert waiting.answer is not None and waiting.by is not None
        for hook in self._hooks:
            hook(prompt, waiting.answer)
        return waiting.answer, waiting.by, waiting.account
