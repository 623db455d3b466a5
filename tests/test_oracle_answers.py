"""analysis.oracle_answers: the world's own dialogues agree with its truthful user; a game on a pool
image whose answers are flipped does not."""

import os

import numpy as np

from analysis import oracle_answers as oa
from data_pipelines import records as rec_lib
from data_pipelines.tabletop import language, semantics
from data_pipelines.tabletop.scene import scene_from_meta


def test_world_dialogues_agree_and_flipped_answers_do_not(tiny_world, tmp_path):
    val = os.path.join(tiny_world["dir"], "val.arrayrecord")
    text = "\n".join(oa.report(val, oa.pool_scenes(tiny_world["dir"], "val"), examples=3))
    checked = next(line for line in text.splitlines() if line.startswith("| all checked"))
    n, agree = checked.split("|")[2].strip(), checked.split("|")[3].split("(")[0].strip()
    assert int(n) > 0 and agree == n, text
    # the world's dialogues start from requests that fit several objects: none singles out its target
    assert all(len(r.meta["candidates0"]) > 1 for r in rec_lib.read_records(val))
    assert "singles out the target (by the scene graph) in 0 (0.0%)" in text, text

    pool = next(r for r in rec_lib.read_records(os.path.join(tiny_world["dir"], "unlabeled.arrayrecord"))
                if len(r.boxes) >= 2)
    scene = scene_from_meta(pool.meta)
    target = 0
    obj = scene.objects[target]
    rng = np.random.default_rng(0)
    yes_q = language.render_question(scene, semantics.Question("yn", semantics.Description(
        category=obj.category, colour=obj.colour)), rng)
    games = []
    for k, answer in enumerate(["yes.", "no."]):  # the truthful answer is yes
        games.append(rec_lib.Record(image=pool.image, width=pool.width, height=pool.height,
                                    image_id=f"{pool.image_id}-t{target}", boxes=pool.boxes, labels=[], target=target,
                                    request=f"give me the {obj.category}", turns=[(yes_q, answer)],
                                    source=f"selfplay_r{k}"))
    rec_lib.write_records(tmp_path / "games.arrayrecord", games)
    rows = [oa.judge(scene, target, g.turns, g.request) for g in games]
    assert [r[0]["agree"] for r in rows] == [True, False] and rows[0][0]["kind"] == "yn"
    text = "\n".join(oa.report(str(tmp_path / "games.arrayrecord"), oa.pool_scenes(tiny_world["dir"], "unlabeled"), 2))
    assert "| yes / no | 2 | 1 (50.0%) |" in text and "| no. |" in text, text
    unique = 2 * (sum(o.category == obj.category for o in scene.objects) == 1)  # "give me the <category>"
    assert f"singles out the target (by the scene graph) in {unique} ({50.0 * unique:.1f}%)" in text, text
    assert oa.pool_id("unlabeled-000012-t3") == "unlabeled-000012" and oa.pool_id("val-000001") == "val-000001"
