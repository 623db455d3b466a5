"""`python -m sinvig_jax.chat`: talk to the agent about one image.

    python -m sinvig_jax.chat --checkpoint workdirs/tabletop_r0 --image scene.png [--request "give me the cup"]

You type the request (unless --request) and answer the agent's questions, one line each. When the
agent answers with a box it is drawn onto `<image stem>_box<k>.png` next to the image (or in
--out_dir). Text typed after a box is an online correction: it is added to the dialogue and the agent
grounds again. `/new` starts a new request on the same image, `/quit` (or EOF) ends. Each agent turn
shows its latency and the stop predictor's p(yes, it is clear).

stdin need not be a terminal: piped lines are read one per turn (and echoed), so a scripted conversation
is `printf 'the red one\\nthe left one\\n' | python -m sinvig_jax.chat --checkpoint W --image I --request R`.
Lines are UTF-8: a piped line that is not ends the run with an error naming it; at a terminal it is
asked for again.

A checkpoint, image or tokenizer that cannot be used is one line, `error: ... (<file>)`, exit 2
(`--debug` shows the traceback).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
from PIL import Image, ImageDraw

from sinvig_jax import cli


def draw_box(image: Image.Image, box: np.ndarray, label: str = "") -> Image.Image:
    """A copy of `image` (original size) with the pixel xyxy box outlined in red."""
    out = image.convert("RGB")
    draw = ImageDraw.Draw(out)
    width = max(1, min(out.size) // 100)
    x0, y0, x1, y1 = (float(v) for v in box)
    draw.rectangle([x0, y0, max(x0, x1), max(y0, y1)], outline=(255, 0, 0), width=width)
    if label:
        draw.text((x0 + 2, max(0.0, y0 - 12)), label, fill=(255, 0, 0))
    return out


class _Lines:
    """Reads one line per turn from a terminal (input()) or a pipe (echoed so transcripts read well).

    Piped lines are read as bytes and decoded as UTF-8 here, so a line that is not UTF-8 is a UserError
    naming it rather than a decoding traceback; at a terminal the line is asked for again."""

    def __init__(self, stream=None):
        self.stream = stream or sys.stdin
        self.tty = self.stream.isatty()
        self.lineno = 0

    def _readline(self) -> str | None:
        buffer = getattr(self.stream, "buffer", None)
        raw = buffer.readline() if buffer is not None else self.stream.readline()
        if not raw:
            return None
        self.lineno += 1
        if isinstance(raw, str):
            return raw
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError as e:
            raise cli.UserError(f"stdin line {self.lineno} is not UTF-8 text (byte {raw[e.start]:#04x} at "
                                f"position {e.start}); chat reads UTF-8 lines (stdin)") from e

    def read(self, prompt: str) -> str | None:
        while True:
            if self.tty:
                try:
                    line = input(prompt)
                except EOFError:
                    return None
                except UnicodeDecodeError:
                    print("that line is not UTF-8 text: type it again", flush=True)
                    continue
            else:
                raw = self._readline()
                if raw is None:
                    return None
                line = raw.rstrip("\r\n")
                print(prompt + line, flush=True)
            if line.strip():
                return line.strip()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m sinvig_jax.chat", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, help="workdir (or checkpoints dir) to load")
    p.add_argument("--image", required=True, help="PNG/JPEG image to talk about")
    p.add_argument("--request", default=None, help="initial request (else read from stdin)")
    p.add_argument("--out_dir", default=None, help="where the box PNGs go (default: next to the image)")
    p.add_argument("--tokenizer", default=None, help="tokenizer model (default: config.tokenizer.path)")
    p.add_argument("--which", default="latest", choices=["latest", "best"])
    p.add_argument("--beam_size", type=int, default=None)
    p.add_argument("--stop_threshold", type=float, default=None, help="p(yes) needed to answer with a box")
    p.add_argument("--max_turns", type=int, default=None, help="questions before the agent must answer")
    p.add_argument("--no_warmup", dest="warmup", action="store_false",
                   help="do not compile the one-query shapes at load (the compilation cache keeps them for next time)")
    cli.add_debug_flag(p)
    a = p.parse_args(argv)
    return cli.run(lambda: _chat(a), debug=a.debug)


def _chat(a: argparse.Namespace) -> int:
    from sinvig_jax.agent import Agent, AgentInputError, prepare_image

    try:
        image = prepare_image(a.image)
    except AgentInputError as e:
        raise cli.UserError(f"{e} (--image {a.image})") from e
    t0 = time.perf_counter()
    agent = Agent.load(a.checkpoint, tokenizer_path=a.tokenizer, which=a.which, beam_size=a.beam_size,
                       stop_threshold=a.stop_threshold, max_turns=a.max_turns,
                       warmup="single" if a.warmup else False)  # the first turn as fast as the later ones
    print(f"loaded {agent.name} in {time.perf_counter() - t0:.1f} s (beam {agent.beam_size}, stop threshold "
          f"{agent.stop_threshold:g}, at most {agent.max_turns} questions); image {image.width}x{image.height}. "
          "Type /new for a new request, /quit to end.", flush=True)
    out_dir = a.out_dir or os.path.dirname(os.path.abspath(a.image))
    os.makedirs(out_dir, exist_ok=True)
    stem = os.path.splitext(os.path.basename(a.image))[0]
    lines = _Lines()

    request = a.request.strip() if a.request and a.request.strip() else lines.read("you (request)> ")
    turns: list[tuple[str, str]] = []
    box = None
    num_boxes = 0
    while request is not None and request != "/quit":
        try:
            if box is None:
                reply = agent.step(image, request, turns)
                if reply.kind == "question":
                    print(f"agent (question, p_yes={reply.p_yes:.2f}, latency {reply.latency_s:.3f} s): "
                          f"{reply.text}", flush=True)
                    answer = lines.read("you> ")
                    if answer is None or answer == "/quit":
                        break
                    if answer == "/new":
                        request, turns = lines.read("you (request)> "), []
                        continue
                    turns.append((reply.text, answer))
                    continue
                what = f"box, p_yes={reply.p_yes:.2f}"
            else:
                text = lines.read("you (correction, /new or /quit)> ")
                if text is None or text == "/quit":
                    break
                if text == "/new":
                    request, turns, box = lines.read("you (request)> "), [], None
                    continue
                reply = agent.correct(image, request, turns, box, text)
                turns = list(reply.turns)
                what = "box after correction"
        except AgentInputError as e:  # e.g. an empty line in a batch script: say so and go on
            print(f"error: {e}", flush=True)
            break
        box = reply.box
        num_boxes += 1
        path = os.path.join(out_dir, f"{stem}_box{num_boxes}.png")
        draw_box(image.image, box, str(num_boxes)).save(path)
        coords = ", ".join(f"{v:.1f}" for v in box)
        print(f"agent ({what}, latency {reply.latency_s:.3f} s): [{coords}] -> {path}", flush=True)
    print(f"bye ({num_boxes} box{'es' if num_boxes != 1 else ''} drawn)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
