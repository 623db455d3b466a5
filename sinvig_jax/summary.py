"""Model summary without allocating weights: parameter counts per part, FLOPs per example, and the training
memory per device on a mesh.

  python -m sinvig_jax.summary --variant huge
  python -m sinvig_jax.summary --config configs/x.py:arg [--config.model.d_model=512 ...]
  python -m sinvig_jax.summary --config configs/sinvig_huge.py --no_flops \\
      --mesh data=1,fsdp=8 --mesh data=8,fsdp=1 --device_gb 80 [--compile]

Memory (`training_memory`, from shapes alone, per device): the state as the trainer shards it (FSDP's
shape rule, models/sharding.py) -- parameters, the configured optimiser's state (Adam: two moments; Muon:
one momentum on its matrices and Adam's moments on the rest), the moving average if any -- one gradient
and one update tree, the device's batch, the activations autodiff saves for the backward pass (the
residuals of `jax.vjp`, counted with and without model.remat) and the backward pass's working set (one
recomputed encoder layer, the logits' gradient). `--compile` also compiles the train step on the mesh and
prints XLA's memory analysis beside it (on CPU with fake devices:
XLA_FLAGS=--xla_force_host_platform_device_count=8). Measured on CPU for the medium variant under
configs/sinvig_huge.py's training options (88M parameters, data=1,fsdp=8, 2 examples per device, remat):
the arguments agree to the byte (136.6 MB), the peak is estimated at 1475 MB against XLA's 1439 MB
(+2.5%). At huge (batch 15 a device) the ResNet's activations, which remat does not cover, are 21 of the
25 GiB saved (docs/PAPER_SCALE.md).

Parameters come from `jax.eval_shape(init)`. FLOPs come from XLA's cost analysis of the lowered
(not compiled) training computation -- forward + backward of the token cross-entropy w.r.t. all
params -- on abstract inputs of one example (full image, max_enc_text_len encoder text,
max_dec_len decoder tokens unless --enc_len/--dec_len say otherwise). It is counted with
dropout off, remat off and layers unrolled (XLA counts a scanned loop body once), so it is the
model's FLOPs, not including rematerialisation. An analytic matmul/attention count of the
transformer is printed beside it as a cross-check.

Huge vs OFA-huge's published ~930M (measured `--variant huge`: 909.4M total, -2.2%):
- vision 43.2M: ResNet-152 stages 1-3 as OFA (GroupNorm has the same 2 params/channel as BN);
- embeddings 78.6M: token table 59520 x 1280 = 76.2M (OFA's 59457 rounded up) + image projection
  1.3M + absolute position tables 1.1M; OFA additionally has two position q/k projections per stack
  (encoder and decoder, 4 x 1280^2 = 6.6M) that turn positions into attention biases, and
  larger position tables (1026 text + 1765 image bucket rows). Our added-position scheme (see
  models/layers.py) has neither; its optional OFA relative-bias tables (`model.rel_pos_bias=True`,
  per layer, per head) add 1.82M (911.19M total);
- encoder 472.6M (24 layers) and decoder 315.1M (12 layers): same layer shapes as OFA with
  NormFormer.
Huge FLOPs (measured, 512 px, 512 encoder text + 256 decoder tokens): forward 2195 GFLOP,
forward+backward 6577 GFLOP per example; lowering both takes ~20-30 s on 2 CPU cores.
"""

from __future__ import annotations

import argparse
import collections
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec as P

from sinvig_jax.models import build_model, dummy_inputs, get_model_config, init_variables
from sinvig_jax.models.encdec import fill_shape_only_markers
from sinvig_jax.models.resnet import resnet_out_channels, resnet_stride

PARTS = ("vision", "embeddings", "encoder", "decoder")


def part_of(path: tuple[str, ...]) -> str:
    """Which summary part a parameter path belongs to."""
    top = path[0]
    if top == "resnet":
        return "vision"
    if top in ("encoder", "decoder"):
        inner = path[1]
        if inner.startswith("layer") or inner == "final_ln":
            return top
    return "embeddings"


def count_params(params: Any) -> dict[str, int]:
    """{part: number of parameters} plus 'total', for real or abstract params."""
    counts = dict.fromkeys(PARTS, 0)
    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        keys = tuple(getattr(k, "key", str(k)) for k in path)
        counts[part_of(keys)] += int(np.prod(leaf.shape))
    counts["total"] = sum(counts.values())
    return counts


def training_flops(model_config: Any, enc_len: int, dec_len: int) -> tuple[float, float, float]:
    """(train FLOPs, forward FLOPs, seconds) per example from XLA cost analysis of the lowered
    forward+backward (remat and scan off so the count is neither inflated nor loop-truncated)."""
    cfg = model_config.copy_and_resolve_references()
    cfg.remat, cfg.scan = False, False
    model = build_model(cfg)
    params = jax.eval_shape(lambda r: init_variables(model, r), jax.random.key(0))
    images, enc_tokens, dec_inputs = dummy_inputs(cfg, 1, enc_len, dec_len, abstract=True)

    def forward(variables: Any, images: Any, enc_tokens: Any, dec_inputs: Any) -> jnp.ndarray:
        logits = model.apply(variables, images, enc_tokens, dec_inputs, train=False)
        logp = jax.nn.log_softmax(logits)
        return -jnp.take_along_axis(logp, dec_inputs[..., None], -1).mean()

    t0 = time.time()
    train = jax.jit(jax.grad(forward)).lower(params, images, enc_tokens, dec_inputs)
    fwd = jax.jit(forward).lower(params, images, enc_tokens, dec_inputs)
    flops = lambda lowered: float(lowered.cost_analysis()["flops"])
    return flops(train), flops(fwd), time.time() - t0


def analytic_transformer_flops(c: Any, enc_len: int, dec_len: int) -> float:
    """Forward matmul + attention FLOPs of the transformer (no vision, no elementwise)."""
    d, f = c.d_model, c.ffn_dim
    grid = c.image_size // resnet_stride(c.resnet_stages)
    s = grid * grid + enc_len
    enc = c.enc_layers * (2 * s * (4 * d * d + 2 * d * f) + 4 * s * s * d)
    dec = c.dec_layers * (2 * dec_len * (4 * d * d + 2 * d * f) + 4 * dec_len * dec_len * d
                          + 2 * s * 2 * d * d + 4 * dec_len * s * d)
    image_proj = 2 * grid * grid * d * resnet_out_channels(c.resnet_depth, c.resnet_width,
                                                           c.resnet_stages)
    logits = 2 * dec_len * d * c.vocab_size
    return float(enc + dec + logits + image_proj)


# -- training memory per device ---------------------------------------------------------------------


def parse_mesh(text: str) -> dict[str, int]:
    """'data=D,fsdp=F' -> {'data': D, 'fsdp': F} (both positive; a missing axis is 1)."""
    out = {"data": 1, "fsdp": 1}
    for part in (p for p in text.split(",") if p.strip()):
        key, sep, value = part.partition("=")
        if not sep or key.strip() not in out or not value.strip().isdigit() or int(value) < 1:
            raise ValueError(f"--mesh {text!r}: expected data=D,fsdp=F with positive sizes (got {part!r})")
        out[key.strip()] = int(value)
    return out


def nbytes(x: Any) -> int:
    """Bytes of one array or ShapeDtypeStruct (PRNG keys included)."""
    return int(np.prod(x.shape)) * int(x.dtype.itemsize)


def tree_bytes(tree: Any) -> int:
    return sum(nbytes(x) for x in jax.tree.leaves(tree))


def sharded_bytes(tree: Any, fsdp: int) -> int:
    """Bytes per device of `tree` under the trainer's FSDP rule (models/sharding.py): a large leaf is
    split `fsdp` ways along one dimension, the rest replicated."""
    from sinvig_jax.models.sharding import param_partition_specs

    specs = param_partition_specs(tree, axis_size=fsdp)
    total = 0
    for x, spec in zip(jax.tree.leaves(tree), jax.tree.leaves(specs, is_leaf=lambda v: isinstance(v, P)),
                       strict=True):
        n = nbytes(x)
        total += n // fsdp if "fsdp" in tuple(spec) else n
    return total


def saved_activation_bytes(model_config: Any, batch: int, enc_len: int, dec_len: int, *, remat: bool,
                           label_smoothing: float = 0.1) -> int:
    """Bytes that autodiff keeps from the forward pass for the backward one (the residuals of `jax.vjp`
    of the token loss, in training mode: dropout masks included), for `batch` examples, the model's
    own parameters among them left out (they are counted as parameters). Shapes only (jax.eval_shape);
    `remat` as model.remat (with it, a layer keeps its input and recomputes the rest)."""
    from sinvig_jax.losses import cross_entropy

    cfg = model_config.copy_and_resolve_references()
    cfg.remat = remat
    model = build_model(cfg)
    params = jax.eval_shape(lambda r: init_variables(model, r), jax.random.key(0))["params"]
    images, enc_tokens, dec_inputs = dummy_inputs(cfg, batch, enc_len, dec_len, abstract=True)

    def loss(p, images, enc_tokens, dec_inputs):
        logits = model.apply({"params": p}, images, enc_tokens, dec_inputs, train=True,
                             rngs={"dropout": jax.random.key(0)})
        tok, _ = cross_entropy(logits, dec_inputs, jnp.ones(dec_inputs.shape, jnp.float32), label_smoothing)
        return tok.mean()

    residuals = jax.tree.leaves(jax.eval_shape(lambda *a: jax.vjp(loss, *a)[1], params, images, enc_tokens,
                                               dec_inputs))
    unmatched = collections.Counter((tuple(x.shape), str(x.dtype)) for x in jax.tree.leaves(params))
    total = 0
    for r in residuals:
        key = (tuple(r.shape), str(r.dtype))
        if unmatched[key] > 0:  # a parameter kept for the backward pass is the parameter itself
            unmatched[key] -= 1
            continue
        total += nbytes(r)
    return total


def training_memory(config: Any, mesh: dict[str, int], *, enc_len: int | None = None, dec_len: int | None = None,
                    batch_per_device: int | None = None) -> dict[str, Any]:
    """Training memory per device (bytes) of `config` (a full train config: model, optim, data, train)
    on a data x fsdp mesh, from shapes alone (docs/PAPER_SCALE.md, "Memory"):
      params, optimizer_state, ema_params  the state, sharded by the trainer's FSDP rule (the configured
                           optimiser's own state tree: Adam's two moments, Muon's momentum + AdamW's moments)
      gradients, updates   one parameter-sized float tree each (the gradients, then the optimiser's update),
                           sharded as the parameters
      batch                the device's slice of the global batch
      activations_remat / activations_no_remat   what autodiff saves for the backward pass
                           (`saved_activation_bytes`) with and without model.remat
      working_set          the transients of the backward pass: with remat, one encoder layer's
                           recomputed forward (its share of the remat-free residuals); the logits' gradient
    `total_remat` / `total_no_remat` add them up; `total` is the config's own remat setting."""
    from sinvig_jax import optim
    from sinvig_jax import train as train_lib

    c = config.model
    data, fsdp = int(mesh["data"]), int(mesh["fsdp"])
    n_dev = data * fsdp
    enc_len = enc_len or c.max_enc_text_len
    dec_len = dec_len or c.max_dec_len
    if batch_per_device is None:
        if config.data.batch_size % n_dev:
            raise ValueError(f"data.batch_size {config.data.batch_size} is not divisible by the mesh's {n_dev} "
                             "devices")
        batch_per_device = config.data.batch_size // n_dev
    model = build_model(c)
    tx, _ = optim.make_optimizer(config.optim, max(int(config.train.total_steps), 1))
    state = jax.eval_shape(lambda r: train_lib.init_state(model, tx, config, r), jax.random.key(0))
    params = sharded_bytes(state.params, fsdp)
    out: dict[str, Any] = {
        "mesh": {"data": data, "fsdp": fsdp}, "batch_per_device": batch_per_device, "enc_len": enc_len,
        "dec_len": dec_len, "optimizer": config.optim.name, "remat": bool(c.remat),
        "params": params, "optimizer_state": sharded_bytes(state.opt_state, fsdp),
        "ema_params": sharded_bytes(getattr(state, "ema_params", {}), fsdp),  # {} when the config keeps none
        "gradients": params, "updates": params,
        "batch": batch_per_device * (c.image_size * c.image_size * 3 * 4 + (enc_len + 2 * dec_len + 1) * 4),
    }
    with_remat = saved_activation_bytes(c, batch_per_device, enc_len, dec_len, remat=True)
    without = saved_activation_bytes(c, batch_per_device, enc_len, dec_len, remat=False)
    grid = c.image_size // resnet_stride(c.resnet_stages)
    enc_tokens = grid * grid + enc_len
    layer_tokens = enc_tokens * c.enc_layers + dec_len * c.dec_layers
    layer = int(max(without - with_remat, 0) * enc_tokens / max(layer_tokens, 1))  # one encoder layer's share
    logits_grad = batch_per_device * dec_len * c.vocab_size * 4
    out.update(activations_remat=with_remat, activations_no_remat=without, layer_recompute=layer,
               logits_grad=logits_grad)
    state_and_grads = sum(out[k] for k in ("params", "optimizer_state", "ema_params", "gradients", "updates", "batch"))
    out["total_remat"] = state_and_grads + with_remat + layer + logits_grad
    out["total_no_remat"] = state_and_grads + without + logits_grad
    out["total"] = out["total_remat"] if c.remat else out["total_no_remat"]
    return out


def memory_table(rows: list[dict[str, Any]], device_gb: float | None) -> str:
    """The per-device memory of `training_memory` rows as a text table (GiB), one column per mesh."""
    gib = lambda b: f"{b / 2**30:9.2f}"  # noqa: E731
    heads = [f"data={r['mesh']['data']},fsdp={r['mesh']['fsdp']}" for r in rows]
    lines = [f"training memory per device (GiB; batch {rows[0]['batch_per_device']} per device, enc "
             f"{rows[0]['enc_len']} text + image tokens, dec {rows[0]['dec_len']}; {rows[0]['optimizer']}; estimates "
             "from shapes):",
             f"  {'':<30s}" + "".join(f"{h:>18s}" for h in heads)]
    names = [("params", "parameters"), ("optimizer_state", "optimizer state"), ("ema_params", "moving average"),
             ("gradients", "gradients"), ("updates", "optimizer update"), ("batch", "batch"),
             ("activations_remat", "activations saved, remat"), ("layer_recompute", "  + one layer recomputed"),
             ("activations_no_remat", "activations saved, no remat"), ("logits_grad", "logits' gradient"),
             ("total_remat", "total with remat"), ("total_no_remat", "total without remat")]
    for key, label in names:
        lines.append(f"  {label:<30s}" + "".join(f"{gib(r[key]):>18s}" for r in rows))
    if device_gb:
        cap = device_gb * 1e9
        for key in ("total_remat", "total_no_remat"):
            fits = ["fits" if r[key] <= cap else "does not fit" for r in rows]
            label = f"{device_gb:g} GB, {'with' if key == 'total_remat' else 'without'} remat"
            lines.append(f"  {label:<30s}" + "".join(f"{f:>18s}" for f in fits))
    return "\n".join(lines)


def compiled_memory(config: Any, mesh: dict[str, int], *, enc_len: int | None = None,
                    dec_len: int | None = None) -> dict[str, int]:
    """XLA's memory analysis of the compiled train step (`train.make_train_step`, the trainer's shardings,
    donated state) per device, on the first data x fsdp devices there are (on CPU, fake ones:
    XLA_FLAGS=--xla_force_host_platform_device_count=N); abstract inputs only."""
    import functools

    from jax.sharding import NamedSharding

    from sinvig_jax import optim
    from sinvig_jax import train as train_lib

    c = config.model
    n = mesh["data"] * mesh["fsdp"]
    if jax.device_count() < n:
        raise ValueError(f"the mesh needs {n} devices, {jax.device_count()} here (on CPU set "
                         f"XLA_FLAGS=--xla_force_host_platform_device_count={n} before jax starts)")
    enc_len = enc_len or c.max_enc_text_len
    dec_len = dec_len or c.max_dec_len
    m = jax.make_mesh((mesh["data"], mesh["fsdp"]), ("data", "fsdp"), devices=jax.devices()[:n],
                      axis_types=(jax.sharding.AxisType.Auto,) * 2)
    model = build_model(c)
    tx, schedule = optim.make_optimizer(config.optim, max(int(config.train.total_steps), 1))
    init = functools.partial(train_lib.init_state, model, tx, config)
    abstract = jax.eval_shape(init, jax.random.key(0))
    shardings = train_lib.state_shardings(abstract, m)
    state = jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), abstract, shardings)
    bsh = NamedSharding(m, P(train_lib.BATCH_AXES))
    b = config.data.batch_size
    shapes = {"image": ((b, c.image_size, c.image_size, 3), jnp.float32), "enc_tokens": ((b, enc_len), jnp.int32),
              "dec_inputs": ((b, dec_len), jnp.int32), "dec_targets": ((b, dec_len), jnp.int32),
              "task_id": ((b,), jnp.int32)}
    batch = {k: jax.ShapeDtypeStruct(s, d, sharding=bsh) for k, (s, d) in shapes.items()}
    step = jax.jit(train_lib.make_train_step(model, tx, schedule, config), in_shardings=(shardings, bsh),
                   out_shardings=(shardings, None), donate_argnums=0)
    ma = step.lower(state, batch).compile().memory_analysis()
    return {"arguments": int(ma.argument_size_in_bytes), "outputs": int(ma.output_size_in_bytes),
            "aliased": int(ma.alias_size_in_bytes), "temp": int(ma.temp_size_in_bytes),
            "peak": int(ma.argument_size_in_bytes + ma.output_size_in_bytes - ma.alias_size_in_bytes
                        + ma.temp_size_in_bytes)}


def summarize(model_config: Any, enc_len: int | None = None, dec_len: int | None = None,
              flops: bool = True) -> str:
    """The summary text for one model config."""
    c = model_config
    enc_len = enc_len or c.max_enc_text_len
    dec_len = dec_len or c.max_dec_len
    model = build_model(c)
    variables = jax.eval_shape(lambda r: init_variables(model, r), jax.random.key(0))
    counts = count_params(variables["params"])
    lines = [f"model {c.get('variant', '?')}: d_model {c.d_model}, layers {c.enc_layers}/"
             f"{c.dec_layers}, heads {c.num_heads}, ffn {c.ffn_dim}, ResNet-{c.resnet_depth} "
             f"x{c.resnet_stages} stages (width {c.resnet_width}, {c.norm} norm), "
             f"{c.image_size}px, vocab {c.vocab_size}",
             "parameters:"]
    lines += [f"  {k:<11s}{counts[k] / 1e6:10.2f}M" for k in (*PARTS, "total")]
    if flops:
        train, fwd, secs = training_flops(c, enc_len, dec_len)
        grid = c.image_size // resnet_stride(c.resnet_stages)
        lines += [f"FLOPs per example (enc {grid * grid} image + {enc_len} text tokens, dec "
                  f"{dec_len} tokens; XLA cost analysis of the lowered jit, {secs:.0f}s):",
                  f"  forward      {fwd / 1e9:12.3f} GFLOP",
                  f"  fwd+bwd      {train / 1e9:12.3f} GFLOP  (training; excludes remat)",
                  f"  analytic transformer forward (matmuls+attention): "
                  f"{analytic_transformer_flops(c, enc_len, dec_len) / 1e9:.3f} GFLOP"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--config", help="config spec, e.g. configs/x.py:arg (uses config.model)")
    group.add_argument("--variant", help="a sizes.get_model_config variant, e.g. huge")
    parser.add_argument("--enc_len", type=int, default=None, help="encoder text tokens")
    parser.add_argument("--dec_len", type=int, default=None, help="decoder tokens")
    parser.add_argument("--no_flops", action="store_true", help="parameter counts only")
    parser.add_argument("--mesh", action="append", default=None, metavar="data=D,fsdp=F",
                        help="also the training memory per device on this mesh (repeat for several; needs --config: "
                             "its optimiser and data.batch_size)")
    parser.add_argument("--device_gb", type=float, default=None, help="with --mesh: say what fits a device this big")
    parser.add_argument("--batch_per_device", type=int, default=None,
                        help="with --mesh: examples per device (default data.batch_size / devices)")
    parser.add_argument("--compile", action="store_true",
                        help="with --mesh: also compile the train step on the mesh and print XLA's memory analysis "
                             "(on CPU: XLA_FLAGS=--xla_force_host_platform_device_count=N; slow for big models)")
    args, overrides = parser.parse_known_args(argv)
    if args.config:
        from sinvig_jax.config_lib import load_config  # lazy: only needed for config files

        config = load_config(args.config, overrides)
        model_config = config.model
    else:
        if overrides:
            parser.error(f"unknown arguments {overrides} (overrides need --config)")
        if args.mesh:
            parser.error("--mesh needs --config (the optimiser and batch size come from it)")
        config, model_config = None, get_model_config(args.variant)
    fill_shape_only_markers(model_config)  # no tokenizer read here
    print(summarize(model_config, args.enc_len, args.dec_len, flops=not args.no_flops))
    if args.mesh:
        try:
            meshes = [parse_mesh(m) for m in args.mesh]
        except ValueError as e:
            parser.error(str(e))
        rows = [training_memory(config, m, enc_len=args.enc_len, dec_len=args.dec_len,
                                batch_per_device=args.batch_per_device) for m in meshes]
        print(memory_table(rows, args.device_gb))
        if args.compile:
            for m, row in zip(meshes, rows, strict=True):
                got = compiled_memory(config, m, enc_len=args.enc_len, dec_len=args.dec_len)
                est = row["total"]
                print(f"XLA memory analysis, data={m['data']},fsdp={m['fsdp']} ({jax.devices()[0].platform}): "
                      + ", ".join(f"{k} {v / 2**30:.3f} GiB" for k, v in got.items())
                      + f"; estimate {est / 2**30:.3f} GiB ({est / max(got['peak'], 1) - 1:+.0%})")


if __name__ == "__main__":
    main(sys.argv[1:])
