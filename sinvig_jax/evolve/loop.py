"""The self-evolution loop: R0, then per round self-play -> polish -> mix -> train -> evaluate.

WORKDIR layout (every stage writes `<stage>.done.json` last, atomically; a rerun skips finished stages
and each stage resumes its own partial work: self-play and polishing chunk by chunk, training from its
checkpoints):
    evolve_config.json        the loop's config; a resume under another config is refused, naming the keys
    world/                    the tabletop world + tokenizer, when `config.world` is "" (the smoke run)
    r0/train/                 R0's workdir (unless config.r0_checkpoint)
    rK/selfplay/              kept self-play games of R(K-1) on the pool (sinvig_jax.selfplay)
    rK/polish/                their LLM polishing and re-grounding filter (sinvig_jax.polish)
    rK/data/                  the round's mixture: links to the world's files + gen_rJ.arrayrecord, J <= K
    rK/train/                 R(K)'s workdir, started from R(K-1)'s weights
    rK/eval/{val,test,hri,crossval}.json   the evaluation of R(K) (R0's under r0/eval/)
    report.md, report.json, report.png     every round so far (sinvig_jax.evolve.report)
"""

from __future__ import annotations

import copy
import dataclasses
import json
import logging
import math
import os
import time
from collections.abc import Callable
from typing import Any

import ml_collections

from data_pipelines import records as rec_lib
from sinvig_jax import chunked, config_lib

log = logging.getLogger("sinvig_jax.evolve")

CONFIG_FILE = "evolve_config.json"
RESUMABLE_KEYS = ("rounds",)  # a resume may run more (or fewer) rounds than before


class EvolveError(ValueError):
    """A workdir or config the loop cannot go on with; the message names the setting or file."""


@dataclasses.dataclass(frozen=True)
class Hosts:
    """This process's place among the hosts sharing WORKDIR (shared storage): every host plays and polishes
    its shard and trains; host 0 alone merges, mixes, evaluates and writes the stages' done files, which
    the others wait for."""

    index: int = 0
    count: int = 1
    poll_s: float = 5.0
    timeout_s: float = 7 * 24 * 3600.0

    @property
    def main(self) -> bool:
        return self.index == 0

    def wait_for(self, path: str) -> None:
        t0 = time.monotonic()
        while not os.path.exists(path):
            if time.monotonic() - t0 > self.timeout_s:
                raise EvolveError(f"host {self.index}: gave up waiting for {path} after {self.timeout_s:.0f} s")
            time.sleep(self.poll_s)


ONE_HOST = Hosts()


# -- config and stages ------------------------------------------------------------------------------


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(d, dict):
        out: dict[str, Any] = {}
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: d}


def check_config(workdir: str, config: ml_collections.ConfigDict,
                 defaults: ml_collections.ConfigDict | None = None) -> None:
    """Stores the loop's config in WORKDIR, or checks that the stored one is the same (names the keys).

    `defaults`: the config file's own values (no command-line overrides). A field the stored config
    lacks was added to the code since the run began; it is no difference where it holds that default."""
    path = os.path.join(workdir, CONFIG_FILE)
    now = json.loads(config.to_json_best_effort())
    if os.path.exists(path):
        with open(path, encoding="utf-8") as f:
            old = json.load(f)
        a, b = _flatten(old), _flatten(now)
        if defaults is not None:
            d = _flatten(json.loads(defaults.to_json_best_effort()))
            added = sorted(k for k in set(b) - set(a) if k in d and d[k] == b[k])
            if added:
                log.warning("%s: fields added to the code since this run began, at their defaults: %s",
                            path, ", ".join(added))
                a.update({k: b[k] for k in added})
        # a switch removed from the code since the run began (config_lib.REMOVED_FIELDS, and
        # REMOVED_MODEL_FIELDS where the run had it off: a model switch that was on gives other weights)
        removed = {f"train.{sec}.{key}" for sec, fields in config_lib.REMOVED_FIELDS.items() for key in fields}
        removed |= {f"train.model.{key}" for key, off in config_lib.REMOVED_MODEL_FIELDS.items()
                    if config_lib.is_off(a.get(f"train.model.{key}"), off)}
        diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k) and k not in RESUMABLE_KEYS
                      and not (k in removed and k not in b))
        if diff:
            raise EvolveError(f"{path} was written with another config: "
                              + "; ".join(f"{k}: {a.get(k)!r} there, {b.get(k)!r} now" for k in diff[:8])
                              + (f" (and {len(diff) - 8} more)" if len(diff) > 8 else "")
                              + ". Resume with the same config or use another --workdir.")
    os.makedirs(workdir, exist_ok=True)
    chunked.write_json(path, now)


def stage(directory: str, name: str, fn: Callable[[], dict[str, Any]], *, hosts: Hosts = ONE_HOST,
          every_host: bool = False) -> dict[str, Any]:
    """Runs `fn` unless `directory/<name>.done.json` says it finished; returns its result (with wall time).

    With several hosts, `fn` runs on host 0 only (the others wait for its done file) unless `every_host`
    (sharded or collective work); host 0 writes the done file either way."""
    done = os.path.join(directory, f"{name}.done.json")
    if not os.path.exists(done):
        os.makedirs(directory, exist_ok=True)
        if hosts.main or every_host:
            log.info("stage %s: %s", os.path.basename(directory), name)
            t0 = time.perf_counter()
            result = dict(fn())
            result["wall_s"] = round(time.perf_counter() - t0, 1)
            if hosts.main:
                chunked.write_json(done, result)
                return result
        hosts.wait_for(done)
    with open(done, encoding="utf-8") as f:
        return json.load(f)


# -- the world and R0 -------------------------------------------------------------------------------


def world_dir(config, workdir: str) -> str:
    return config.world or os.path.join(workdir, "world")


def ensure_world(config, workdir: str) -> dict[str, Any]:
    """Writes the tabletop world and its tokenizer where they are missing."""
    from data_pipelines.tabletop import WorldConfig, write_dataset
    from sinvig_jax.tokenizer import Tokenizer

    d = world_dir(config, workdir)
    if config.world_size == "none":  # real data, converted to records beforehand (docs/DATASETS.md)
        tok = str(config.train.tokenizer.path)
        for path, what in ((d, "config.world (the record directory)"), (tok, "config.train.tokenizer.path")):
            if not os.path.exists(path):
                raise EvolveError(f"{what} {path!r} does not exist")
        return {"dir": d, "tokenizer": tok}
    tok = os.path.join(d, "tokenizer.model")
    if not os.path.exists(os.path.join(d, "stats.json")):
        cfg = WorldConfig.small() if config.world_size == "small" else WorldConfig()
        write_dataset(d, cfg, progress=False)
    if not os.path.exists(tok):
        with open(os.path.join(d, "corpus.txt"), encoding="utf-8") as f:
            Tokenizer.train(f.readlines(), tok, vocab_size=int(config.train.tokenizer.vocab_size))
    return {"dir": d, "tokenizer": tok}


def base_train_config(config, world: dict[str, Any]) -> ml_collections.ConfigDict:
    """R0's training config on the world, with the data mode (HE / HO) applied."""
    c = copy.deepcopy(config.train)
    c.unlock()
    c.data.dir, c.tokenizer.path = world["dir"], world["tokenizer"]
    c.seed = int(config.seed)
    if config.data_mode == "HO":  # dialogue data only: no referring set, no detection or caption examples
        c.data.mixture = {k: v for k, v in dict(c.data.mixture).items() if k in config.dialogue_sources}
        c.data.source_tasks = {k: v for k, v in dict(c.data.source_tasks).items() if k in config.dialogue_sources}
        c.data.tasks.update({"detection": 0.0, "caption": 0.0})
    elif config.data_mode != "HE":
        raise EvolveError(f"config.data_mode must be 'HE' or 'HO', got {config.data_mode!r}")
    return c


def train_round(config_k: ml_collections.ConfigDict, workdir: str) -> dict[str, Any]:
    from sinvig_jax import train as train_lib

    final = train_lib.train(config_k, workdir)
    return {"workdir": workdir, "final": {k: float(v) for k, v in final.items() if isinstance(v, (int, float))},
            "total_steps": int(config_k.train.total_steps)}


# -- one round's data -------------------------------------------------------------------------------


def run_selfplay(config, checkpoint: str, world: dict, out: str, k: int, hosts: Hosts = ONE_HOST) -> dict[str, Any]:
    from sinvig_jax import selfplay

    s = config.selfplay
    argv = ["--checkpoint", checkpoint, "--data", world["dir"], "--split", s.split, "--out", out, "--round", str(k),
            "--games_per_image", str(s.games_per_image), "--min_iou", str(s.min_iou), "--chunk", str(s.chunk),
            "--seed", str(int(config.seed) * 1000 + k), "--tokenizer", world["tokenizer"], "--no_progress"]
    argv += ["--max_records", str(s.max_records)] if s.max_records else []
    argv += [] if s.caption else ["--no_caption"]
    argv += ["--answers_fit"] if s.get("answers_fit") else []
    argv += ["--oracle_user"] if s.get("oracle_user") else []
    argv += ["--dialogue_needed"] if s.get("dialogue_needed") else []
    argv += ["--devices", str(s.get("devices", "1"))]
    argv += ["--shard", str(hosts.index), "--num_shards", str(hosts.count)]
    selfplay.run(selfplay.build_parser().parse_args(argv))
    summary = _merged(out, hosts, lambda: selfplay.merge(out), selfplay.summarize_parts)
    return {"path": summary["merged"]["path"], "kept": summary["merged"]["records"],
            "games": int(summary.get("games", 0)), "keep_rate": summary.get("keep_rate"),
            "mean_turns": summary.get("mean_turns")}


def _merged(out: str, hosts: Hosts, merge: Callable[[], tuple[str, int]], summarize: Callable[[str], dict]) -> dict:
    """Every shard's chunks merged (host 0 merges once all are published; the others wait for it)."""
    if hosts.count > 1:
        run = chunked.load_run(out)
        for stem in chunked.all_stems(out, run):
            hosts.wait_for(stem + ".arrayrecord")
    target = os.path.join(out, f"{chunked.load_run(out)['name']}.arrayrecord")
    if hosts.main and not os.path.exists(target):
        merge()
    hosts.wait_for(target)
    return {**summarize(out), "merged": {"path": target, "records": _count_records(target)}}


def run_polish(config, checkpoint: str, world: dict, data: str, out: str, k: int,
               hosts: Hosts = ONE_HOST) -> dict[str, Any]:
    from sinvig_jax.polish import __main__ as polish_cli

    p = config.polish
    argv = ["--data", data, "--out", out, "--checkpoint", checkpoint, "--tokenizer", world["tokenizer"],
            "--llm", p.llm, "--llm_batch", str(p.llm_batch), "--name", f"polished_r{k}", "--fallback", p.fallback,
            "--num_scenarios", str(p.num_scenarios), "--min_iou", str(p.min_iou), "--max_tokens", str(p.max_tokens),
            "--chunk", str(p.chunk), "--rewrite", p.get("rewrite", "dialogue"),
            "--seed", str(int(config.seed) * 1000 + k), "--no_progress"]
    argv += ["--max_games", str(p.max_games)] if p.max_games else []
    argv += ["--shard", str(hosts.index), "--num_shards", str(hosts.count)]
    polish_cli.run(polish_cli.build_parser().parse_args(argv))
    s = _merged(out, hosts, lambda: chunked.merge(out), polish_cli.summarize)
    return {"path": s["merged"]["path"], "records": s["merged"]["records"], "acceptance": s["acceptance"],
            "rejections": s["rejections"], "counts": s["counts"]}


def mix_round(config, world: dict, workdir: str, k: int, selfplay_out: dict | None, polish_out: dict | None) -> dict:
    """The round's data directory: links to the world's files, this round's generated data
    (`gen_r<k>`: the polished games, then the kept games beyond those polished, raw) and the earlier
    rounds' generated data. `selfplay_out` None (`round.generated=False`, the steps-only control):
    no generated data, the round trains on the other sources at their rate."""
    d = os.path.join(workdir, f"r{k}", "data")
    os.makedirs(d, exist_ok=True)
    for name in os.listdir(world["dir"]):
        if name.endswith(".arrayrecord"):
            _link(os.path.join(world["dir"], name), os.path.join(d, name))
    earlier = range(1, k) if selfplay_out is not None else ()  # the earlier rounds' generated data
    for j in earlier:
        _link(os.path.join(workdir, f"r{j}", "data", f"gen_r{j}.arrayrecord"), os.path.join(d, f"gen_r{j}.arrayrecord"))

    def generated():
        n_polished = 0
        if polish_out is not None:
            for r in rec_lib.read_records(polish_out["path"]):
                n_polished += 1
                yield r
        polished_games = int(polish_out["counts"].get("games", 0)) if polish_out else 0
        for i, r in enumerate(rec_lib.read_records(selfplay_out["path"])):
            if i >= polished_games:
                yield r

    n_gen = 0
    if selfplay_out is not None:
        n_gen = rec_lib.write_records(os.path.join(d, f"gen_r{k}.arrayrecord"), generated())
        if n_gen == 0:
            raise EvolveError(f"round {k}: self-play kept no game ({selfplay_out['path']}), nothing to train on")
    base = base_train_config(config, world)
    mixture = {name: float(config.round.epochs_other) for name, w in dict(base.data.mixture).items() if w > 0}
    mixture.update({f"gen_r{j}": float(config.round.epochs_other) for j in earlier})
    if selfplay_out is not None:
        mixture[f"gen_r{k}"] = float(config.round.epochs_generated)
    sizes = {name: _count_records(os.path.join(d, f"{name}.arrayrecord")) for name in mixture}
    examples = sum(mixture[n] * sizes[n] for n in mixture)
    steps = int(config.round.steps) or max(int(config.round.min_steps),
                                           math.ceil(examples / int(base.data.batch_size)))
    return {"dir": d, "mixture": mixture, "sizes": sizes, "examples_per_round": round(examples, 1), "steps": steps,
            "generated": n_gen}


def _count_records(path: str) -> int:
    reader = rec_lib.RecordReader(path)
    try:
        return len(reader)
    finally:
        reader.close()


def _link(src: str, dst: str) -> None:
    rel = os.path.relpath(os.path.abspath(src), os.path.dirname(os.path.abspath(dst)))
    if os.path.islink(dst) and os.readlink(dst) == rel:
        return
    tmp = f"{dst}.tmp-{os.getpid()}"
    if os.path.lexists(tmp):
        os.remove(tmp)
    os.symlink(rel, tmp)
    os.replace(tmp, dst)


def round_train_config(config, world: dict, mix: dict, init_from: str) -> ml_collections.ConfigDict:
    c = base_train_config(config, world)
    c.data.dir = mix["dir"]
    c.data.mixture = dict(mix["mixture"])
    c.train.total_steps, c.train.time_budget_s, c.train.init_from = int(mix["steps"]), 0.0, init_from
    from sinvig_jax.evolve.report import generated_skip_tasks

    skip = generated_skip_tasks(config)
    if skip:  # the self-play data trains every task but these (e.g. the Oracle's, on its own answers)
        unknown = sorted(set(skip) - set(dict(c.data.tasks)))
        if unknown:
            raise EvolveError(f"config.round.generated_skip_tasks: {unknown} are not tasks of config.train.data.tasks "
                              f"({sorted(dict(c.data.tasks))})")
        kept = {t: float(w) for t, w in dict(c.data.tasks).items() if t not in skip}
        c.data.source_tasks = {**dict(c.data.source_tasks),
                               **{name: dict(kept) for name in mix["mixture"] if name.startswith("gen_r")}}
    for item in config.round.overrides:
        key, eq, text = str(item).partition("=")
        if not eq:
            raise EvolveError(f"config.round.overrides: {item!r} must look like 'a.b=value'")
        config_lib.apply_override(c, key, text)
    return c


# -- evaluation -------------------------------------------------------------------------------------


def run_eval(config, checkpoint: str, world: dict, out_dir: str, r0: str | None) -> dict[str, Any]:
    from sinvig_jax import evaluate

    e = config.eval
    common = ["--data", world["dir"], "--tokenizer", world["tokenizer"], "--no_progress",
              "--text_metrics", e.text_metrics, "--seed", str(int(config.seed))]
    common += ["--max_examples", str(e.max_examples)] if e.max_examples else []
    jobs = [("val", ["--split", e.val, "--evals", "mt_vg"]), ("test", ["--split", e.test])]
    jobs += [("hri", ["--split", e.hri])] if e.hri else []
    if e.crossval and r0 is not None and r0 != checkpoint:
        jobs.append(("crossval", ["--split", e.test, "--evals", "ivg",
                                  "--crossval", f"q={checkpoint},g={checkpoint},o={r0};q={r0},g={r0},o={checkpoint}"]))
    results = {}
    for name, extra in jobs:
        out = os.path.join(out_dir, f"{name}.json")
        argv = ["--checkpoint", checkpoint, "--out", out, *common, *extra]

        def one(argv=argv, out=out):
            evaluate.run(evaluate.build_parser().parse_args(argv), argv)
            return {"path": out}

        results[name] = stage(out_dir, name, one)
    return results


# -- the loop ---------------------------------------------------------------------------------------


def run_round(config, workdir: str, world: dict, k: int, previous: str, r0: str, hosts: Hosts = ONE_HOST) -> str:
    """Round k from R(k-1)'s checkpoint `previous`; returns R(k)'s."""
    rd = os.path.join(workdir, f"r{k}")
    sp = po = None
    if config.round.generated:
        sp = stage(rd, "selfplay",
                   lambda: run_selfplay(config, previous, world, os.path.join(rd, "selfplay"), k, hosts),
                   hosts=hosts, every_host=True)
    if config.round.generated and config.polish.enabled:
        po = stage(rd, "polish",
                   lambda: run_polish(config, previous, world, sp["path"], os.path.join(rd, "polish"), k, hosts),
                   hosts=hosts, every_host=True)
    mix = stage(rd, "mix", lambda: mix_round(config, world, workdir, k, sp, po), hosts=hosts)
    ckpt = os.path.join(rd, "train")
    stage(rd, "train", lambda: train_round(round_train_config(config, world, mix, previous), ckpt),
          hosts=hosts, every_host=True)
    stage(rd, "eval", lambda: run_eval(config, ckpt, world, os.path.join(rd, "eval"), r0), hosts=hosts)
    return ckpt


def _import_stages() -> None:
    """Imports every stage's code up front: a broken install fails now, not hours into a run."""
    import sinvig_jax.evaluate  # noqa: F401
    import sinvig_jax.evaluators.dialogue_text  # noqa: F401
    import sinvig_jax.evaluators.games  # noqa: F401
    import sinvig_jax.evaluators.grounding  # noqa: F401
    import sinvig_jax.polish.__main__  # noqa: F401
    import sinvig_jax.selfplay  # noqa: F401
    import sinvig_jax.train  # noqa: F401


def evolve(config: ml_collections.ConfigDict, workdir: str, *, hosts: Hosts = ONE_HOST,
           on_round: Callable[[int], None] | None = None,
           defaults: ml_collections.ConfigDict | None = None) -> dict[str, Any]:
    """Runs (or resumes) R0 .. R<config.rounds>; returns the report's data. `defaults`: the config
    file's values without overrides (`check_config`: fields added since a resumed run began)."""
    from sinvig_jax.evolve import report

    _import_stages()
    if hosts.main:
        check_config(workdir, config, defaults)
    world = stage(workdir, "world", lambda: ensure_world(config, workdir), hosts=hosts)
    r0_dir = os.path.join(workdir, "r0")
    if config.r0_checkpoint:
        r0 = config.r0_checkpoint
    else:
        r0 = os.path.join(r0_dir, "train")
        stage(r0_dir, "train", lambda: train_round(base_train_config(config, world), r0), hosts=hosts,
              every_host=True)
    stage(r0_dir, "eval", lambda: run_eval(config, r0, world, os.path.join(r0_dir, "eval"), None), hosts=hosts)
    previous = r0
    for k in range(0, int(config.rounds) + 1):
        if k:
            previous = run_round(config, workdir, world, k, previous, r0, hosts)
        if hosts.main:
            report.write(workdir, config)
        if on_round is not None:
            on_round(k)
    return report.write(workdir, config) if hosts.main else {"rounds": []}
