"""Evaluators of the InViG benchmark protocol, selected by name (`python -m sinvig_jax.evaluate --evals`).

| name        | what                                                                 | module          |
|-------------|----------------------------------------------------------------------|-----------------|
| mt_vqg      | Questioner on ground-truth prefixes: COCO text metrics, R@1/R@5/rank  | dialogue_text   |
| mt_vqa      | Oracle on ground-truth prefixes: the same                             | dialogue_text   |
| mt_vg       | Guesser on full ground-truth dialogues: SR (IoU > 0.5), mean IoU      | grounding       |
| baselines   | no-dialogue Guesser, random box, random object (/ request candidate)  | grounding       |
| ivg         | self-play games, the model's own Oracle answering                     | games           |
| ivg_user    | the same games, the tabletop world's scripted user answering          | games           |
| hri         | HRI bench: scripted users of several styles, per subset / style       | games           |
"""


class SectionUnavailable(RuntimeError):
    """An evaluator that does not apply here (e.g. no scene graphs for a scripted user)."""


EVALUATORS = ("mt_vqg", "mt_vqa", "mt_vg", "baselines", "ivg", "ivg_user", "hri")
DEFAULT_EVALS = {
    "hri": ("mt_vg", "baselines", "ivg", "hri"),
    None: ("mt_vqg", "mt_vqa", "mt_vg", "baselines", "ivg", "ivg_user"),
}


def default_evals(split: str) -> tuple[str, ...]:
    return DEFAULT_EVALS.get(split, DEFAULT_EVALS[None])
