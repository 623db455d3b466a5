"""The four polishing prompts of the paper, in one place.

Per kept self-play game, from its caption, request and dialogue (SInViG, "LLM polishing"):
  1. KEY_POINTS  -- list the key points of the dialogue: what is asked for and what the answers establish;
  2. SCENARIOS   -- list situations in which a person would make this request;
  3. ENRICH      -- rewrite the dialogue as it would go in one (randomly chosen) scenario: the enriched version;
  4. SIMPLIFY    -- say the enriched dialogue again in plain, short words: the simplified version.

Rewrites use the dialogue layout the parser reads back (`sinvig_jax.polish.dialogue`): one utterance per
line, `human:` for the request and the answers, `agent:` for the questions, in the original order. Each
prompt is a chat (system + user); its completion is the text after the assistant's turn starts.
"""

from __future__ import annotations

from collections.abc import Sequence

from sinvig_jax.llm.base import Message

SYSTEM = ("You help build training data for a household robot that hands people objects from a table. "
          "You follow the requested output format exactly and add nothing else.")

KEY_POINTS = """A person asked the robot for an object and answered its questions.

Scene: {caption}
Dialogue:
{dialogue}

List the key points of this dialogue, one per line starting with "- ": which object the person wants and \
what each answer says about it (keep every colour, position and yes/no exactly)."""

SCENARIOS = """Scene: {caption}
The person wants: {request}
Key points:
{key_points}

List {num_scenarios} short, different everyday situations in which a person would ask for this object, \
one per line starting with "- "."""

ENRICH = """Scene: {caption}
Situation: {scenario}
Key points:
{key_points}

Rewrite the dialogue below as the person would speak in this situation: a natural request that fits the \
situation, then the same questions and the same answers in other words. Keep exactly {num_lines} lines in the \
same order, each starting with "human:" or "agent:" as below. Every answer must mean the same as before: a \
yes stays a yes, a no stays a no, a colour stays that colour.

Dialogue:
{dialogue}

Rewritten dialogue:"""

SIMPLIFY = """Say this dialogue again in plain, short words. Keep exactly {num_lines} lines in the same order, \
each starting with "human:" or "agent:" as below, and keep the meaning of every answer.

Dialogue:
{dialogue}

Simplified dialogue:"""

# `rewrite='lines'`: each utterance rewritten alone (one batched call over every line of every game) and the
# dialogue put back together in its order, so its structure holds by construction. For small local LLMs,
# which rarely keep a whole dialogue's line format (the 135M model: 0 of 64 in the tabletop's round 2).
ENRICH_LINE = """Scene: {caption}
Situation: {scenario}

In a talk about which object on the table the person wants, the {who} said the line below. Say it again \
as the {who} would in this situation, in other words and just as short. Keep every colour, position and \
yes or no exactly. Answer with the new line only.

Line: {line}"""

SIMPLIFY_LINE = """Say the line below again in plain, short words. Keep every colour, position and yes or no \
exactly. Answer with the new line only.

Line: {line}"""

REWRITES = ("dialogue", "lines")
STEPS = ("key_points", "scenarios", "enriched", "simplified")
VARIANTS = ("enriched", "simplified")


def chat(user: str) -> list[Message]:
    return [{"role": "system", "content": SYSTEM}, {"role": "user", "content": user}]


def key_points(caption: str, dialogue: str) -> list[Message]:
    return chat(KEY_POINTS.format(caption=caption or "a table with objects", dialogue=dialogue))


def scenarios(caption: str, request: str, key_points_text: str, num_scenarios: int) -> list[Message]:
    return chat(SCENARIOS.format(caption=caption or "a table with objects", request=request,
                                 key_points=key_points_text, num_scenarios=num_scenarios))


def enrich(caption: str, scenario: str, key_points_text: str, dialogue: str, num_lines: int) -> list[Message]:
    return chat(ENRICH.format(caption=caption or "a table with objects", scenario=scenario,
                              key_points=key_points_text, dialogue=dialogue, num_lines=num_lines))


def simplify(dialogue: str, num_lines: int) -> list[Message]:
    return chat(SIMPLIFY.format(dialogue=dialogue, num_lines=num_lines))


def enrich_line(caption: str, scenario: str, speaker: str, line: str) -> list[Message]:
    who = "robot" if speaker == "agent" else "person"
    return chat(ENRICH_LINE.format(caption=caption or "a table with objects", scenario=scenario, who=who, line=line))


def simplify_line(line: str) -> list[Message]:
    return chat(SIMPLIFY_LINE.format(line=line))


def bullet_list(items: Sequence[str]) -> str:
    return "\n".join(f"- {s}" for s in items)


class IdentityLLM:
    """Not an LLM: every rewrite is the prompt's dialogue unchanged, key points and scenarios are empty.

    A control for the loop (polishing that changes nothing, through the same filter) and the smoke
    runs' backend; `--llm identity`."""

    name = "identity"
    accepts_images = False

    def complete(self, prompts: Sequence[Sequence[Message]], *, max_tokens: int = 256, temperature: float = 0.0,
                 seed: int = 0) -> list[str]:
        out = []
        for p in prompts:
            user = p[-1]["content"]
            if "Dialogue:\n" in user:
                out.append(user.split("Dialogue:\n", 1)[1].split("\n\n", 1)[0])
            else:  # a line prompt (rewrite='lines') ends with its line
                out.append(user.rsplit("\nLine: ", 1)[1] if "\nLine: " in user else "")
        return out

    def close(self) -> None:
        pass
