"""The train step's fast paths compute what the plain ones do: convolutions as dots (model.conv_impl), the
max pool as the max of its strided views, with the same parameters, values and gradients."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sinvig_jax.models.resnet import ResNet, conv_layer, max_pool


class _OneConv(nn.Module):
    impl: str
    features: int
    k: int
    s: int
    p: int

    @nn.compact
    def __call__(self, x):
        return conv_layer(self.impl, self.features, self.k, self.s, self.p, dtype=jnp.float32,
                          param_dtype=jnp.float32, name="conv")(x)


def _train_loss_and_grads(module, variables, args, reduce):
    """((loss, (output, updated batch_stats)), gradients) of reduce(module(*args, train=True)), jitted."""
    def loss(params):
        out, stats = module.apply({**variables, "params": params}, *args, train=True, mutable=["batch_stats"])
        return reduce(out), (out, stats)

    return jax.jit(jax.value_and_grad(loss, has_aux=True))(variables["params"])


@pytest.mark.parametrize("k,s,p", [(1, 1, 0), (1, 2, 0), (3, 1, 1), (3, 2, 1), (7, 2, 3), (4, 4, 0)])
def test_dot_conv_is_the_lax_conv(k, s, p):
    """Same 'kernel' (shape and initial values), the same outputs and gradients to float rounding, for
    every conv the ResNet has: 1x1 (and strided, the projections), 3x3 (strided), the 7x7/2 and 4x4/4 stems."""
    x = jnp.asarray(np.random.default_rng(0).standard_normal((2, 12, 12, 5)), jnp.float32)
    lax_conv, dot_conv = _OneConv("lax", 6, k, s, p), _OneConv("dot", 6, k, s, p)
    v_lax, v_dot = lax_conv.init(jax.random.key(1), x), dot_conv.init(jax.random.key(1), x)
    np.testing.assert_array_equal(v_lax["params"]["conv"]["kernel"], v_dot["params"]["conv"]["kernel"])
    assert v_dot["params"]["conv"]["kernel"].shape == (k, k, 5, 6)

    def out_and_grads(module, v):
        y = module.apply(v, x)
        gx, gp = jax.grad(lambda x, v: (module.apply(v, x) ** 2).sum(), argnums=(0, 1))(x, v)
        return y, gx, gp["params"]["conv"]["kernel"]

    for a, b in zip(out_and_grads(lax_conv, v_lax), out_and_grads(dot_conv, v_dot), strict=True):
        assert a.shape == b.shape
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5 * float(jnp.abs(a).max()))


def test_max_pool_is_nn_max_pool_bit_for_bit():
    """Values and gradients equal to reduce-window's, ties included (flat, ReLU-zero and border windows)."""
    rng = np.random.default_rng(0)
    x = np.maximum(rng.standard_normal((2, 10, 10, 3)), 0).astype(np.float32)
    x[:, :4, :4] = 0.5  # a flat region: every window in it is a tie
    x = jnp.asarray(x)
    w = jnp.asarray(rng.standard_normal((2, 5, 5, 3)), jnp.float32)

    def ref(x):
        return nn.max_pool(x, (3, 3), strides=(2, 2), padding=[(1, 1), (1, 1)])

    def taps(x):
        return max_pool(x, 3, 2, 1)

    np.testing.assert_array_equal(taps(x), ref(x))
    g_ref, g_taps = (jax.grad(lambda x, f=f: (f(x) * w).sum())(x) for f in (ref, taps))
    np.testing.assert_array_equal(g_taps, g_ref)
    assert float(jnp.abs(g_ref[:, :4, :4]).sum()) > 0  # the tied region gets gradient


@pytest.mark.parametrize("depth,stages,stem", [(10, 2, "patch"), (50, 1, "conv")])
def test_resnet_conv_impls_share_parameters_and_agree(depth, stages, stem):
    """Both implementations of a whole backbone (BatchNorm, train mode): one parameter tree and batch
    statistics, equal initial values, the same features and gradients to float rounding."""
    x = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (2, 16, 16, 3)), jnp.float32)
    nets = [ResNet(depth, 8, stages, norm="batch", stem=stem, conv_impl=impl) for impl in ("lax", "dot")]
    v = [jax.jit(n.init)(jax.random.key(0), x) for n in nets]
    assert jax.tree.structure(v[0]) == jax.tree.structure(v[1])
    for a, b in zip(jax.tree.leaves(v[0]), jax.tree.leaves(v[1]), strict=True):
        np.testing.assert_array_equal(a, b)

    square_mean = lambda out: (out ** 2).mean()  # noqa: E731
    (l0, (o0, s0)), g0 = _train_loss_and_grads(nets[0], v[0], (x,), square_mean)
    (l1, (o1, s1)), g1 = _train_loss_and_grads(nets[1], v[1], (x,), square_mean)
    np.testing.assert_allclose(l0, l1, rtol=1e-5)
    np.testing.assert_allclose(o0, o1, rtol=1e-4, atol=1e-5)
    for a, b in zip(jax.tree.leaves((g0, s0)), jax.tree.leaves((g1, s1)), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5 * max(1.0, float(jnp.abs(a).max())))


def test_unknown_conv_impl_is_named():
    x = jnp.zeros((1, 8, 8, 3))
    with pytest.raises(ValueError, match="conv_impl 'fft'"):
        ResNet(10, 8, 1, conv_impl="fft").init(jax.random.key(0), x)


@pytest.mark.slow  # two encoder-decoders compiled with their gradients: ~25 s on 2 shared cores
def test_model_fast_paths_keep_the_model():
    """The whole encoder-decoder (BatchNorm ResNet, NormFormer) with model.conv_impl='dot': one parameter
    tree with the same initial values, the same training loss and logits to float rounding, gradients and
    updated BatchNorm statistics likewise."""
    from sinvig_jax.models import build_model, get_model_config, init_variables

    def config(**kw):
        c = get_model_config("tabletop_tiny")
        c.update(d_model=32, num_heads=2, enc_layers=1, dec_layers=1, ffn_dim=64, resnet_depth=10, resnet_width=8,
                 resnet_stages=1, image_size=16, max_enc_text_len=8, max_dec_len=6, vocab_size=64, dropout=0.0,
                 drop_path=0.0, norm="batch", normformer=True, resnet_stem="conv", **kw)
        return c

    rng = np.random.default_rng(0)
    batch = (jnp.asarray(rng.uniform(-1, 1, (2, 16, 16, 3)), jnp.float32),
             jnp.asarray(rng.integers(4, 64, (2, 8)), jnp.int32), jnp.asarray(rng.integers(4, 64, (2, 6)), jnp.int32))
    models = [build_model(config()), build_model(config(conv_impl="dot"))]
    v = [jax.jit(lambda r, m=m: init_variables(m, r))(jax.random.key(0)) for m in models]
    assert jax.tree.structure(v[0]) == jax.tree.structure(v[1])
    for a, b in zip(jax.tree.leaves(v[0]), jax.tree.leaves(v[1]), strict=True):
        np.testing.assert_array_equal(a, b)

    log_softmax_mean = lambda logits: jax.nn.log_softmax(logits).mean()  # noqa: E731
    (l0, (o0, s0)), g0 = _train_loss_and_grads(models[0], v[0], batch, log_softmax_mean)
    (l1, (o1, s1)), g1 = _train_loss_and_grads(models[1], v[1], batch, log_softmax_mean)
    np.testing.assert_allclose(l0, l1, rtol=1e-6)
    np.testing.assert_allclose(o0, o1, rtol=1e-5, atol=1e-5)
    for a, b in zip(jax.tree.leaves((g0, s0)), jax.tree.leaves((g1, s1)), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6 * max(1.0, float(jnp.abs(a).max())))


def test_profile_op_names_and_classes():
    """benchmarks/profile_step.py charges a fusion without an op_name to what it calls, else to its first user,
    and sorts op_names into the op classes of its table."""
    from benchmarks.profile_step import category, op_names

    hlo = """
%fused_computation.1 (p0: f32[2]) -> f32[2] {
  %p0 = f32[2]{0} parameter(0)
  ROOT %m = f32[2]{0} multiply(%p0, %p0), metadata={op_name="jit(train_step)/jvp(EncoderDecoder)/encoder/ffn_ln/mul"}
}

ENTRY %main (a: f32[2]) -> f32[2] {
  %a = f32[2]{0} parameter(0)
  %transpose_copy_fusion.3 = f32[2]{0} fusion(%a), kind=kLoop, calls=%fused_computation.9
  %ynn_fusion.2 = f32[2]{0} fusion(%transpose_copy_fusion.3), kind=kCustom, calls=%fused_computation.1
  ROOT %d = f32[2]{0} add(%ynn_fusion.2, %a), metadata={op_name="jit(train_step)/add"}
}
"""
    names = op_names(hlo)
    assert names["ynn_fusion.2"].endswith("ffn_ln/mul")  # from the computation it calls
    assert names["transpose_copy_fusion.3"] == names["ynn_fusion.2"]  # from its user
    assert category(names["ynn_fusion.2"]) == "normalisation"
    assert category(names["d"]) == "optimizer"
    assert category("jit(train_step)/transpose(jvp(EncoderDecoder))/EncoderDecoder.encode/resnet/stage1_block1/"
                    "conv2/dot_general") == "convolutions"
    assert category("jit(train_step)/jvp(EncoderDecoder)/EncoderDecoder.decode/btd,vd->btv/dot_general") == "dots"


@pytest.mark.parametrize("k,f", [(12, 5), (5, 12)])
@pytest.mark.parametrize("barrier", [False, True])
def test_channel_dot_is_einsum(k, f, barrier):
    """models/dots.channel_dot: einsum's values and gradients, whichever operand its backward transposes."""
    from sinvig_jax.models.dots import channel_dot

    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.standard_normal((2, 3, 4, k)), jnp.float32)
    w = jnp.asarray(rng.standard_normal((k, f)), jnp.float32)
    t = jnp.asarray(rng.standard_normal((2, 3, 4, f)), jnp.float32)

    def loss(dot):
        return lambda x, w: (jnp.tanh(dot(x, w)) * t).sum()

    ref = jax.value_and_grad(loss(lambda x, w: jnp.einsum("...k,kf->...f", x, w)), argnums=(0, 1))(x, w)
    got = jax.value_and_grad(loss(lambda x, w: channel_dot(x, w, barrier)), argnums=(0, 1))(x, w)
    for a, b in zip(jax.tree.leaves(ref), jax.tree.leaves(got), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    # bf16 operands, float32 out (the logits' form): gradients in the operands' dtypes
    xb, wb = x.astype(jnp.bfloat16), w.astype(jnp.bfloat16)
    out = channel_dot(xb, wb, barrier, jnp.float32)
    assert out.dtype == jnp.float32
    gx, gw = jax.grad(lambda x, w: (channel_dot(x, w, barrier, jnp.float32) * t).sum(), argnums=(0, 1))(xb, wb)
    assert gx.dtype == jnp.bfloat16 and gw.dtype == jnp.bfloat16
    np.testing.assert_allclose(np.asarray(gx, np.float32), np.einsum("bhwf,kf->bhwk", t, np.asarray(wb, np.float32)),
                               rtol=2e-2, atol=2e-2)


def test_dot_bound_reads_the_dots_of_an_hlo_module():
    """benchmarks/dot_bound.py: each dot's operand shapes (from their defining lines), dimension numbers and
    FLOPs; XLA convolutions counted apart."""
    from benchmarks.dot_bound import step_dots

    hlo = """
%fused_computation.1 (param_0.1: f32[64,128], param_1.1: f32[128,32]) -> f32[64,32] {
  %param_0.1 = f32[64,128]{1,0} parameter(0)
  %param_1.1 = f32[128,32]{1,0} parameter(1)
  ROOT %dot.7 = f32[64,32]{1,0} dot(%param_0.1, %param_1.1), lhs_contracting_dims={1}, rhs_contracting_dims={0}
}

ENTRY %main (a: f32[4,8,16], b: f32[4,16,8], x: f32[2,6,6,3]) -> f32[4,8,8] {
  %a = f32[4,8,16]{2,1,0} parameter(0)
  %b = f32[4,16,8]{2,1,0} parameter(1)
  %x = f32[2,6,6,3]{3,2,1,0} parameter(2)
  %c = f32[2,6,6,4]{3,2,1,0} convolution(%x, %x), window={size=3x3}, dim_labels=b01f_01io->b01f
  ROOT %d = f32[4,8,8]{2,1,0} dot(%a, %b), lhs_batch_dims={0}, lhs_contracting_dims={2}, DIMS
}
""".replace("DIMS", "rhs_batch_dims={0}, rhs_contracting_dims={1}")
    dots, convs = step_dots(hlo)
    assert convs == 1
    assert [(d["lhs"], d["rhs"], d["dims"], d["flops"]) for d in dots] == [
        ((64, 128), (128, 32), (((1,), (0,)), ((), ())), 2 * 64 * 32 * 128),
        ((4, 8, 16), (4, 16, 8), (((2,), (1,)), ((0,), (0,))), 2 * 4 * 8 * 8 * 16)]
