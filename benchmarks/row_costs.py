"""What batching can save per row: each role call's time at each batch bucket, warm, in one process.

    python -m benchmarks.row_costs --checkpoint workdirs/tabletop_r0 [--text_lengths 32,48] [--repeats 15]

The service's actions are role calls on cached image features: the stop predictor, then the Questioner
(a question) or the Guesser (a box); a session's first action also encodes its image (`image`: the
image's preprocessing and the ResNet, once a session). On a machine whose rows cost the same in a batch
as alone, batching cannot raise throughput much whatever the batcher does; this measures that cost per
row. Every program
is compiled first (`Agent.warm_up`), then each (role, batch, text length) call is timed `--repeats`
times, the calls interleaved round by round; the tables give the median ms a call and a row, wall and
CPU (the process's, every thread). The last lines give an action's model time a row (stop + question,
stop + box) at batch 1 and at the cheapest bucket, and their ratio: with every core already busy (the
service's workers), the CPU ratio is the most that batching can gain on the model's share of an action.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import time

import jax
import jax.numpy as jnp
import numpy as np

from sinvig_jax import malloc


def measure(agent, batches, lengths, repeats: int) -> dict[tuple[str, int, int], float]:
    from sinvig_jax.inference import ImageFeatures

    agent.warm_up(batch_sizes=batches, text_lengths=lengths)
    gray = np.full((agent.image_size, agent.image_size, 3), 128, np.uint8)
    one = agent.image_features([gray]).feats
    calls = {"stop": lambda f, e: agent.role.stop_prob(agent.variables, f, e),
             "ask": lambda f, e: agent._text_fn(f, e)[0],
             "ground": lambda f, e: agent.role.generate(agent.variables, f, e, kind="box",
                                                        beam_size=agent.beam_size)[0]}
    inputs = {(b, n): (ImageFeatures(jnp.repeat(one, b, 0)), jnp.ones((b, n), jnp.int32))
              for b in batches for n in lengths}
    times: dict[tuple[str, int, int], list[float]] = {(r, b, n): [] for r in calls for b, n in inputs}
    images = {b: [gray] * b for b in batches}
    calls["image"] = lambda f, e: agent.image_features(images[len(f)]).feats  # f: any b rows; e unused
    times.update({("image", b, 0): [] for b in batches})
    inputs.update({(b, 0): inputs[b, lengths[0]] for b in batches})
    cpu: dict[tuple[str, int, int], list[float]] = {k: [] for k in times}
    for (r, b, n) in times:  # once more each, outside the timing
        jax.block_until_ready(calls[r](*inputs[b, n]))
    for _ in range(repeats):
        for (r, b, n), ts in times.items():
            t, c = time.perf_counter(), time.process_time()
            jax.block_until_ready(calls[r](*inputs[b, n]))
            ts.append(time.perf_counter() - t)
            cpu[r, b, n].append(time.process_time() - c)
    return {k: float(np.median(v)) for k, v in times.items()}, {k: float(np.median(v)) for k, v in cpu.items()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True, help="a train workdir")
    p.add_argument("--batches", default="1,2,4,8,16,32")
    p.add_argument("--text_lengths", default="32,48")
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("--json", default="", help="also write the medians here")
    a = p.parse_args(argv)
    a.batches = [int(x) for x in a.batches.split(",")]
    lengths = [int(x) for x in a.text_lengths.split(",")]
    from sinvig_jax.agent import Agent

    agent = Agent.load(a.checkpoint, max_batch=max(a.batches))
    load = os.getloadavg()
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    print(f"# row_costs on {platform.node()} ({os.cpu_count()} CPUs, load {load[0]:.2f}), {time.strftime('%Y-%m-%d')}, "
          f"{commit or 'no git'}; {a.checkpoint}, beam {agent.beam_size}, "
          f"median of {a.repeats}")
    wall, cpu = measure(agent, a.batches, lengths, a.repeats)
    for title, t in (("wall", wall), ("CPU (every thread of the process)", cpu)):
        print(f"\n{title}: | role | text | " + " | ".join(f"b{b}: ms (a row)" for b in a.batches) + " |")
        print("|---|---|" + "---|" * len(a.batches))
        for r, ns in (("image", [0]), ("stop", lengths), ("ask", lengths), ("ground", lengths)):
            for n in ns:
                print(f"| {r} | {n} | " + " | ".join(f"{1e3 * t[r, b, n]:.2f} ({1e3 * t[r, b, n] / b:.2f})"
                                                     for b in a.batches) + " |")
    print()
    for n in lengths:
        for name, second in (("stop + question", "ask"), ("stop + box", "ground")):
            for title, t in (("wall", wall), ("CPU", cpu)):
                row = {b: (t["stop", b, n] + t[second, b, n]) / b for b in a.batches}
                best = min(row, key=row.get)
                print(f"- {name}, text {n}, {title}: {1e3 * row[1]:.2f} ms a row at batch 1, {1e3 * row[best]:.2f} "
                      f"at batch {best}: {row[1] / row[best]:.2f}x")
        for title, t in (("wall", wall), ("CPU", cpu)):
            row = {b: (t["image", b, 0] + t["stop", b, n] + t["ask", b, n]) / b for b in a.batches}
            best = min(row, key=row.get)
            print(f"- a session's start (image + stop + question), text {n}, {title}: {1e3 * row[1]:.2f} ms a row at "
                  f"batch 1, {1e3 * row[best]:.2f} at batch {best}: {row[1] / row[best]:.2f}x")
    print("Wall time a row falls with the batch partly because a larger call spreads over the cores; CPU time a "
          "row is what bounds a server whose workers already keep every core busy.")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({f"{title}/{r}/{b}/{n}": v for title, t in (("wall", wall), ("cpu", cpu))
                       for (r, b, n), v in t.items()}, f, indent=1)
    return 0


if __name__ == "__main__":
    malloc.reexec_with_tunables()
    raise SystemExit(main())
