"""The per-round report of an evolve workdir: report.json, report.md and report.png.

Everything is read back from the stages' files (`<stage>.done.json`, the evaluations' JSON), so the
report can be rebuilt at any time, also of a run still going: `python -m sinvig_jax.evolve --report W`.
"""

from __future__ import annotations

import json
import os
from typing import Any

from sinvig_jax import chunked

HEADLINE = (("val_mt_vg", "val MT-VG"), ("test_mt_vg", "test MT-VG"), ("ivg", "IVG (model Oracle)"),
            ("ivg_user", "IVG (scripted user)"), ("hri", "HRI bench"), ("hri_formal", "HRI, held-out formal style"))


def _load(path: str) -> dict[str, Any] | None:
    if not os.path.exists(path):
        return None
    with open(path, encoding="utf-8") as f:
        return json.load(f)


def _sr(section: dict | None) -> float | None:
    return None if not section else section.get("success_rate")


def round_row(workdir: str, k: int) -> dict[str, Any] | None:
    """Everything measured of round k so far (None before its first stage)."""
    rd = os.path.join(workdir, f"r{k}")
    if not os.path.isdir(rd):
        return None
    ev = os.path.join(rd, "eval")
    val, test, hri, cv = (_load(os.path.join(ev, f"{n}.json")) for n in ("val", "test", "hri", "crossval"))
    row: dict[str, Any] = {"round": k}
    sec = lambda r, name: (r or {}).get("sections", {}).get(name)  # noqa: E731
    row["val_mt_vg"] = _sr(sec(val, "mt_vg"))
    row["test_mt_vg"] = _sr(sec(test, "mt_vg"))
    row["ivg"], row["ivg_user"] = _sr(sec(test, "ivg")), _sr(sec(test, "ivg_user"))
    for role in ("mt_vqg", "mt_vqa"):
        s = sec(test, role)
        if s:
            ret = s.get("retrieval") or {}  # None where the split had too few examples to rank candidates
            row[role] = {**{k2: v for k2, v in (s.get("text") or {}).items() if v is not None},
                         **{f"R@{n}": ret.get(f"r{n}") for n in (1, 5)}, "mean_rank": ret.get("mean_rank")}
    h = sec(hri, "hri")
    if h:
        row["hri"] = h.get("success_rate")
        row["hri_per_subset"] = {s: v.get("success_rate") for s, v in h.get("per_subset", {}).items()}
        row["hri_per_style"] = {s: v.get("success_rate") for s, v in h.get("per_style", {}).items()}
        row["hri_formal"] = row["hri_per_style"].get("formal")
    if cv:
        entries = cv.get("crossval", {}).get("entries", [])
        labels = (f"Questioner + Guesser R{k}, Oracle R0", f"Questioner + Guesser R0, Oracle R{k}")  # loop.run_eval
        row["crossval"] = [{"label": labels[i] if i < len(labels) else e["label"], "ivg": _sr(e.get("ivg"))}
                           for i, e in enumerate(entries)]
    stages = {}
    for name in ("selfplay", "polish", "mix", "train", "eval"):
        d = _load(os.path.join(rd, f"{name}.done.json"))
        if d is not None:
            stages[name] = d
    row["wall_s"] = {n: d.get("wall_s") for n, d in stages.items()}
    if "selfplay" in stages:
        row["selfplay"] = {k2: stages["selfplay"].get(k2) for k2 in ("games", "kept", "keep_rate", "mean_turns")}
    if "polish" in stages:
        row["polish"] = {k2: stages["polish"].get(k2) for k2 in ("acceptance", "rejections", "records")}
    if "mix" in stages:
        row["data"] = {k2: stages["mix"].get(k2) for k2 in ("sizes", "mixture", "steps", "generated")}
    return row


def collect(workdir: str, rounds: int) -> list[dict[str, Any]]:
    return [r for r in (round_row(workdir, k) for k in range(rounds + 1)) if r is not None]


def _pct(x: float | None) -> str:
    return "" if x is None else f"{100 * x:.1f}"


def _text_cell(m: dict | None) -> str:
    if not m:
        return ""
    cider = f"{m['CIDEr']:.3f}" if m.get("CIDEr") is not None else "-"
    return f"{cider} / {_pct(m.get('R@1'))}"


def markdown(rows: list[dict[str, Any]], config_note: str) -> str:
    lines = ["# Self-evolution report", "", config_note, "",
             "| round | " + " | ".join(t for _, t in HEADLINE) + " | MT-VQG CIDEr / R@1 | MT-VQA CIDEr / R@1 |",
             "|---|" + "---|" * (len(HEADLINE) + 2)]
    for r in rows:
        text = [_text_cell(r.get(m)) for m in ("mt_vqg", "mt_vqa")]
        lines.append(f"| R{r['round']} | " + " | ".join(_pct(r.get(k)) for k, _ in HEADLINE) + " | "
                     + " | ".join(text) + " |")
    lines += ["", "## HRI bench by subset and style", "", "| round | subsets | styles |", "|---|---|---|"]
    for r in rows:
        if r.get("hri_per_subset"):
            lines.append(f"| R{r['round']} | " + ", ".join(f"{s} {_pct(v)}" for s, v in r["hri_per_subset"].items())
                         + " | " + ", ".join(f"{s} {_pct(v)}" for s, v in r["hri_per_style"].items()) + " |")
    cv = [(r["round"], e) for r in rows for e in r.get("crossval", [])]
    if cv:
        lines += ["", "## Cross-validation of roles (IVG, the paper's Table 3)", "", "| round | roles | IVG |",
                  "|---|---|---|"]
        lines += [f"| R{k} | {e['label']} | {_pct(e['ivg'])} |" for k, e in cv]
    lines += ["", "## Data and time per round", "",
              "| round | self-play games / kept (rate) | polished: enriched / simplified accepted, games polished "
              "| generated records | steps | wall s: selfplay / polish / mix / train / eval |",
              "|---|---|---|---|---|---|"]
    for r in rows:
        sp, da, w = r.get("selfplay") or {}, r.get("data") or {}, r["wall_s"]
        po = (r.get("polish") or {}).get("acceptance") or {}
        lines.append(f"| R{r['round']} | {sp.get('games', '')} / {sp.get('kept', '')} ({_pct(sp.get('keep_rate'))}) | "
                     + (f"{_pct(po.get('enriched'))} / {_pct(po.get('simplified'))}, {_pct(po.get('games_polished'))}"
                        if po else "") + f" | {da.get('generated', '')} | {da.get('steps', '')} | "
                     + " / ".join(str(w.get(n, "")) for n in ("selfplay", "polish", "mix", "train", "eval")) + " |")
    rej = [(r["round"], v, why) for r in rows
           for v, why in ((r.get("polish") or {}).get("rejections") or {}).items() if why]
    if rej:
        lines += ["", "## Polishing rejections", "", "| round | variant | reasons (count) |", "|---|---|---|"]
        lines += [f"| R{k} | {v} | " + ", ".join(f"{a} {n}" for a, n in why.items()) + " |" for k, v, why in rej]
    return "\n".join(lines) + "\n"


def plot(rows: list[dict[str, Any]], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    xs = [r["round"] for r in rows]
    for key, title in HEADLINE:
        ys = [None if r.get(key) is None else 100 * r[key] for r in rows]
        if any(y is not None for y in ys):
            ax.plot(xs, [float("nan") if y is None else y for y in ys], marker="o", label=title)
    ax.set_xticks(xs, [f"R{x}" for x in xs])
    ax.set_xlabel("round")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 100)
    ax.set_title("Self-evolution by round")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    tmp = f"{path}.tmp-{os.getpid()}.png"
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)


def generated_skip_tasks(config) -> tuple[str, ...]:
    """`config.round.generated_skip_tasks`: the tasks the rounds' self-play data does not train."""
    return tuple(config.round.get("generated_skip_tasks", ()) or ())


def write(workdir: str, config) -> dict[str, Any]:
    rows = collect(workdir, int(config.rounds))
    note = (f"Workdir `{workdir}`; rounds {config.rounds}, data mode {config.data_mode}, polishing "
            + (f"with `{config.polish.llm}` (first {config.polish.max_games or 'all'} kept games)"
               if config.polish.enabled else "off (raw self-play dialogues)")
            + ("" if config.round.get("generated", True) else "; **no generated data** (the steps-only control: "
               "each round trains on the other sources alone)")
            + ("; in self-play the world's truthful scripted user states the requests and answers (an upper "
               "bound, `selfplay.oracle_user`)" if config.selfplay.get("oracle_user", False) else "")
            + (f"; the self-play data does not train {', '.join(f'`{t}`' for t in skip)} "
               "(`round.generated_skip_tasks`)" if (skip := generated_skip_tasks(config))
               else "")
            + (f"; the rounds train with {', '.join(rates)}" if (rates := [
                f"`{o}`" for o in config.round.overrides if str(o).startswith("optim.")]) else "")
            + ". Success rates in %.")
    data = {"workdir": workdir, "rounds": rows, "config": json.loads(config.to_json_best_effort())}
    chunked.write_json(os.path.join(workdir, "report.json"), data)
    md = os.path.join(workdir, "report.md")
    with open(f"{md}.tmp-{os.getpid()}", "w", encoding="utf-8") as f:
        f.write(markdown(rows, note))
    os.replace(f"{md}.tmp-{os.getpid()}", md)
    if rows:
        plot(rows, os.path.join(workdir, "report.png"))
    return data
