"""Which words of the held-out splits the training splits never have, by phrasing style.

  python -m analysis.unseen_words [--data data/tabletop] [--train train,refer] [--splits val,test]

The vocabulary is every lower-case word of the training splits' requests, questions, answers and
captions. For each held-out split it prints, per style (tabletop meta `style`), the dialogues whose
request or answers hold a word outside that vocabulary, those whose answers do, and the most common
such words. A word R0 never read has an embedding that no gradient moved: an answer whose polarity
rests on one ("affirmative.", "that is incorrect.") says nothing to a model trained on these splits.
"""

import argparse
import collections
import os
import re

from data_pipelines.records import read_records

WORD = re.compile(r"[a-z]+")


def words(text: str) -> list[str]:
    return WORD.findall(text.lower())


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default="data/tabletop")
    p.add_argument("--train", default="train,refer", help="comma-separated splits that make the vocabulary")
    p.add_argument("--splits", default="val,test", help="comma-separated splits to check")
    p.add_argument("--top", type=int, default=12, help="unseen words listed per split")
    a = p.parse_args()
    seen: set[str] = set()
    for split in a.train.split(","):
        for rec in read_records(os.path.join(a.data, f"{split}.arrayrecord")):
            seen.update(words(" ".join([rec.request, rec.caption, *(q + " " + s for q, s in rec.turns)])))
    print(f"{len(seen)} words in {a.train}")
    for split in a.splits.split(","):
        total, any_unseen, in_answers = collections.Counter(), collections.Counter(), collections.Counter()
        unseen_words = collections.Counter()
        for rec in read_records(os.path.join(a.data, f"{split}.arrayrecord")):
            style = str((rec.meta or {}).get("style", "?"))
            total[style] += 1
            new = [w for t in [rec.request, *(s for _, s in rec.turns)] for w in words(t) if w not in seen]
            unseen_words.update(new)
            any_unseen[style] += bool(new)
            in_answers[style] += any(w not in seen for _, s in rec.turns for w in words(s))
        print(f"\n{split}: dialogues with an unseen word in the request or an answer / in an answer, of all, by style")
        for style in sorted(total):
            print(f"  {style:10s} {any_unseen[style]:4d} / {in_answers[style]:4d} of {total[style]}")
        print("  most common unseen words: " + ", ".join(f"{w} ({n})" for w, n in unseen_words.most_common(a.top)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
