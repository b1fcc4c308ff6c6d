"""Plain-pytree networks: `*_init(key, ...) -> params` / `*_apply(params, x)` (no Flax).

Parameters are lists of dicts of arrays. Static choices (activation, dropout rate) are keyword
arguments of `apply`, never leaves of the pytree; whether a layer has LayerNorm is read from the
pytree's structure (a `"ln_scale"` key), which is static under `jit`.
Ensembles (twin critics, E-of-10) are built with `ensemble_init` and applied with `ensemble_apply`
(both `vmap`).

Optional conv torso (depth images, `mlp_init(..., image=(start, H, W))`): the input's elements
`[start, start + H*W)` are a row-major (H, W) image; `params[0]` is then the torso
`{"conv": [...], "stride": ..., "layout": ...}` and `mlp_apply` replaces the image by its conv
features before the Dense layers. The torso's static settings live in the *shapes* of zero-size
float32 leaves (`"stride": zeros((stride, 0))`, `"layout": zeros((start, H, W, 0))`): shapes are
static under `jit` and `vmap`, the leaves hold no numbers (Adam, `flat=True` included, global-norm
clipping, Polyak, `save_run_state` / `load_run_state` and `jax.tree` maps pass them through as
empty arrays), and the params stay a plain pytree of arrays with no auxiliary Python object.
"""
from __future__ import annotations

import math
from typing import Callable, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp

from refhil_jax.config import check_image, check_sizes

LN_EPS = 1e-6
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


def _dense_init(key, n_in: int, n_out: int, init: str, scale: float):
    if init == "orthogonal":
        w = jax.nn.initializers.orthogonal(scale)(key, (n_in, n_out), jnp.float32)
    elif init == "lecun":
        w = scale * jax.nn.initializers.lecun_normal()(key, (n_in, n_out), jnp.float32)
    else:
        raise ValueError(f"init={init!r} is not one of ('lecun', 'orthogonal')")
    return {"w": w, "b": jnp.zeros((n_out,), jnp.float32)}


# ---- conv torso for depth images ------------------------------------------------------------

CONV_KERNEL, CONV_STRIDE = 3, 2
CONV_CHANNELS = (16, 32, 32)   # 32 x 32 image -> 4 x 4 x 32 = 512 features
"""Defaults of the conv torso: 3 x 3 kernels, stride 2 (every conv halves each side)."""
CONV_PADDING = "SAME"
"""Padding of every conv. Choice: SAME (zero padding, output side `ceil(n / stride)`), so any
image of at least 1 x 1 pixel leaves at least one feature pixel; 'VALID' with two 3 x 3 / 2
convs would need images of at least 7 x 7."""


def conv_output_shape(height: int, width: int, channels: Sequence[int] = CONV_CHANNELS,
                      kernel: int = CONV_KERNEL, stride: int = CONV_STRIDE) -> Tuple[int, int, int]:
    """`(h, w, c)` of the torso's last feature map for a (height, width) image: SAME padding maps
    each side `n -> ceil(n / stride)` per conv (independent of `kernel`); `c = channels[-1]`.
    The torso's feature count is `h * w * c`."""
    del kernel   # SAME: the output size does not depend on it
    h, w = height, width
    for _ in channels:
        h, w = -(-h // stride), -(-w // stride)
    return h, w, int(channels[-1])


def conv_init(key, height: int, width: int, channels: Sequence[int] = CONV_CHANNELS,
              kernel: int = CONV_KERNEL, stride: int = CONV_STRIDE):
    """Conv torso for one-channel (height, width) images: `len(channels)` convs of
    `kernel x kernel`, stride `stride`, SAME padding (`CONV_PADDING`), each followed by ReLU.

    Returns `{"conv": [{"w": (k, k, c_in, c_out), "b": (c_out,)}, ...],
    "stride": zeros((stride, 0))}`
    (HWIO kernels, LeCun-normal with fan-in `k * k * c_in`, zero biases; the stride is carried by
    the shape of the zero-size leaf, static under jit). `height` / `width` are only validated
    (the weights do not depend on them); `conv_output_shape` gives the feature map's shape.
    """
    check_sizes("image height/width", (height, width))
    check_sizes("conv_channels", channels)
    check_sizes("kernel/stride", (kernel, stride))
    keys = jax.random.split(key, len(channels))
    layers, c_in = [], 1
    for k, c_out in zip(keys, channels):
        # drawn as the (k*k*c_in, c_out) matrix (same fan-in, same LeCun normal), then reshaped:
        # a 4-D truncated-normal draw took ~10x longer to compile on XLA:CPU (4.1 s vs 0.4 s)
        wgt = jax.nn.initializers.lecun_normal()(k, (kernel * kernel * c_in, c_out), jnp.float32)
        layers.append({"w": wgt.reshape(kernel, kernel, c_in, c_out),
                       "b": jnp.zeros((c_out,), jnp.float32)})
        c_in = c_out
    return {"conv": layers, "stride": jnp.zeros((stride, 0), jnp.float32)}


def _same_pad(n: int, kernel: int, stride: int) -> Tuple[int, int]:
    """XLA's SAME padding of one side of length `n`: output `ceil(n / stride)`, the total pad
    split with the smaller half first."""
    total = max((-(-n // stride) - 1) * stride + kernel - n, 0)
    return total // 2, total - total // 2


def conv_apply(torso, image):
    """Conv features of `image` (..., H, W) -> (..., F), `F = h * w * c` (`conv_output_shape`).

    Each conv: `relu(conv(x, w, stride, SAME) + b)` on NHWC (one input channel), then the last
    map is flattened row-major over (h, w, c). Leading dims are flattened to one batch axis N and
    restored, so it works for single rows, batches and under `vmap`.

    The conv is computed as im2col + one matmul (the k x k strided shifts of the padded map
    concatenated on the channel axis, times the HWIO kernel reshaped to (k*k*c_in, c_out)): the
    same numbers as `lax.conv_general_dilated` (tested against a NumPy loop), but on XLA:CPU its
    update (forward + backward, and vmapped over an ensemble) ran ~19x slower than the plain MLP's
    (287 vs 15 ms, refhil, batch 64, 16 x 16 images); as dots it is ordinary GEMMs everywhere.
    """
    stride = torso["stride"].shape[-2]
    lead, (height, width) = image.shape[:-2], image.shape[-2:]
    x = image.reshape((math.prod(lead), height, width, 1))
    for layer in torso["conv"]:
        k, _, c_in, c_out = layer["w"].shape
        _, h, w, _ = x.shape
        (t, bt), (lf, rt) = _same_pad(h, k, stride), _same_pad(w, k, stride)
        xp = jnp.pad(x, ((0, 0), (t, bt), (lf, rt), (0, 0)))
        oh, ow = -(-h // stride), -(-w // stride)
        cols = [xp[:, i:i + (oh - 1) * stride + 1:stride, j:j + (ow - 1) * stride + 1:stride, :]
                for i in range(k) for j in range(k)]
        x = jnp.concatenate(cols, axis=-1) @ layer["w"].reshape(k * k * c_in, c_out)
        x = jax.nn.relu(x + layer["b"])
    return x.reshape(lead + (math.prod(x.shape[1:]),))


def random_shift(images, pad: int, key):
    """DrQ's random shift (Yarats et al. 2021): each image of `images` (..., H, W) padded by `pad`
    pixels on every side (edge replicated) and cropped back to (H, W) at an offset drawn
    uniformly from {0, ..., 2 pad}^2, independently per image. `pad = 0`: the images unchanged."""
    if pad == 0:
        return images
    lead, (h, w) = images.shape[:-2], images.shape[-2:]
    x = images.reshape((-1, h, w))
    xp = jnp.pad(x, ((0, 0), (pad, pad), (pad, pad)), mode="edge")
    off = jax.random.randint(key, (x.shape[0], 2), 0, 2 * pad + 1)
    crop = jax.vmap(lambda im, o: jax.lax.dynamic_slice(im, (o[0], o[1]), (h, w)))(xp, off)
    return crop.reshape(lead + (h, w))


def shift_observations(obs, image, pad: int, key):
    """`obs` (..., obs_dim) with its row-major image `obs[..., start:start + H*W]` (`image =
    (start, H, W)`) randomly shifted by `random_shift`; every other element unchanged."""
    start, h, w = image
    img = obs[..., start:start + h * w].reshape(obs.shape[:-1] + (h, w))
    img = random_shift(img, pad, key).reshape(obs.shape[:-1] + (h * w,))
    return jnp.concatenate([obs[..., :start], img, obs[..., start + h * w:]], axis=-1)


def augment_batches(batches, image, pad: int, key):
    """Every `Batch` of the `batches` dict with its `obs` and `next_obs` images shifted
    (`shift_observations`), each batch and each of the two with its own key. The update that
    `CommonConfig.image_shift > 0` wraps around every variant (`refhil_jax.make_agent`)."""
    if pad == 0:
        return batches
    out = {}
    for i, name in enumerate(sorted(batches)):
        b = batches[name]
        k_o, k_n = jax.random.split(jax.random.fold_in(key, i))
        data = b.data._replace(obs=shift_observations(b.data.obs, image, pad, k_o),
                               next_obs=shift_observations(b.data.next_obs, image, pad, k_n))
        out[name] = b._replace(data=data)
    return out


def has_torso(params) -> bool:
    """Static: does this MLP start with a conv torso (`mlp_init(..., image=...)`)?"""
    return len(params) > 0 and isinstance(params[0], dict) and "conv" in params[0]


def image_layout(torso) -> Tuple[int, int, int]:
    """`(start, height, width)` of the image inside the input, read from the shape of the
    torso's zero-size `"layout"` leaf (its last 4 dims, so a stacked torso reads the same)."""
    start, height, width, _ = torso["layout"].shape[-4:]
    return start, height, width


def encode_apply(torso, x):
    """`[x_pre, image, x_post] -> [x_pre, conv_apply(image), x_post]` on the last axis, with
    `(start, H, W)` from `image_layout(torso)`: `x_pre = x[..., :start]`, the image is
    `x[..., start:start + H*W]` reshaped row-major to (H, W), `x_post` the rest."""
    start, height, width = image_layout(torso)
    end = start + height * width
    img = x[..., start:end].reshape(x.shape[:-1] + (height, width))
    return jnp.concatenate([x[..., :start], conv_apply(torso, img), x[..., end:]], axis=-1)


def mlp_init(key, sizes: Sequence[int], *, layer_norm: bool = False, init: str = "lecun",
             final_scale: float = 1.0, image: Optional[Tuple[int, int, int]] = None,
             conv_channels: Sequence[int] = CONV_CHANNELS):
    """MLP with layer widths `sizes = (in, h1, ..., out)`.

    Hidden layers are Dense -> [LayerNorm(eps=1e-6)] -> activation; the last layer is Dense only,
    its weights scaled by `final_scale` (small values give near-zero initial outputs).

    `image=(start, height, width)`: the input's elements `[start, start + H*W)` are a row-major
    depth image. The params then start with a conv torso (`conv_init(..., conv_channels)` plus
    `"layout": zeros((start, H, W, 0))`), and the first Dense layer takes
    `sizes[0] - H*W + F` inputs (`F` = the torso's features). Its key is split off first; with
    `image=None` the params (structure and values) are exactly those of a plain MLP.
    """
    if len(sizes) < 2:
        raise ValueError(f"sizes={tuple(sizes)!r} needs at least input and output widths")
    torso = []
    if image is not None:
        check_image(image)
        start, height, width = image
        if start + height * width > sizes[0]:
            raise ValueError(f"image={tuple(image)!r} ends at {start + height * width}, beyond "
                             f"the input width {sizes[0]}")
        k_conv, key = jax.random.split(key)
        t = conv_init(k_conv, height, width, conv_channels)
        t["layout"] = jnp.zeros((start, height, width, 0), jnp.float32)
        torso = [t]
        sizes = (sizes[0] - height * width + math.prod(conv_output_shape(height, width,
                                                                          conv_channels)),
                 *sizes[1:])
    keys = jax.random.split(key, len(sizes) - 1)
    params = []
    for i, (k, n_in, n_out) in enumerate(zip(keys, sizes[:-1], sizes[1:])):
        last = i == len(sizes) - 2
        layer = _dense_init(k, n_in, n_out, init, final_scale if last else 1.0)
        if layer_norm and not last:
            layer["ln_scale"] = jnp.ones((n_out,), jnp.float32)
            layer["ln_bias"] = jnp.zeros((n_out,), jnp.float32)
        params.append(layer)
    return torso + params


def layer_norm(x, scale, bias, eps: float = LN_EPS):
    mean = jnp.mean(x, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(x - mean), axis=-1, keepdims=True)
    return (x - mean) * jax.lax.rsqrt(var + eps) * scale + bias


def mlp_apply(params, x, *, activation: Callable = jax.nn.relu, dropout_rate: float = 0.0,
              key=None):
    """Apply an MLP to `x` (any leading dims). Dropout (inverted) is used only when `key` is given.

    With a conv torso (`has_torso`, static), `x` first goes through `encode_apply` (the image part
    replaced by its conv features; no dropout or `activation` there: ReLU), then the Dense layers.
    """
    if has_torso(params):
        x = encode_apply(params[0], x)
        params = params[1:]
    if dropout_rate > 0.0 and key is not None:
        keys = jax.random.split(key, max(len(params) - 1, 1))
    for i, layer in enumerate(params):
        x = x @ layer["w"] + layer["b"]
        if i == len(params) - 1:
            break
        if "ln_scale" in layer:
            x = layer_norm(x, layer["ln_scale"], layer["ln_bias"])
        x = activation(x)
        if dropout_rate > 0.0 and key is not None:
            keep = jax.random.bernoulli(keys[i], 1.0 - dropout_rate, x.shape)
            x = jnp.where(keep, x / (1.0 - dropout_rate), 0.0)
    return x


def ensemble_init(init_fn: Callable, key, n: int):
    """`n` independent copies of `init_fn(key)`, stacked on a leading axis."""
    return jax.vmap(init_fn)(jax.random.split(key, n))


def ensemble_apply(apply_fn: Callable, params, *args, **kwargs):
    """Apply stacked params to shared inputs: output has a leading ensemble axis."""
    return jax.vmap(lambda p: apply_fn(p, *args, **kwargs))(params)


def concat_apply(fn: Callable, groups, axis: int = 0):
    """`[fn(*g) for g in groups]` computed as one application of the row-wise `fn` to the groups'
    row-concatenation (one matmul per layer instead of one per group), split back along `axis`
    of the output (0 for a plain MLP, 1 for an ensemble's `(E, rows, ...)`).

    `groups`: argument tuples whose arrays have a leading row axis (sizes may differ).
    """
    sizes = [g[0].shape[0] for g in groups]
    out = fn(*[jnp.concatenate(parts, 0) for parts in zip(*groups)])
    return jnp.split(out, [sum(sizes[:i + 1]) for i in range(len(sizes) - 1)], axis=axis)


# ---- heads ---------------------------------------------------------------------------------

def tanh_actor_apply(params, obs, **kw):
    """Deterministic actor: `tanh(MLP(obs))` in [-1, 1]^d_a."""
    return jnp.tanh(mlp_apply(params, obs, **kw))


def gaussian_apply(params, obs, **kw):
    """Diagonal Gaussian head: MLP outputs `[mean, log_std]`; log_std clipped to [-5, 2].

    Used untransformed by the SiLRI reference `beta(a|s)` and, through `tanh_gaussian_sample`,
    by the SAC actor.
    """
    out = mlp_apply(params, obs, **kw)
    mean, log_std = jnp.split(out, 2, axis=-1)
    return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


def gaussian_log_prob(mean, log_std, x):
    """Log density of a diagonal Gaussian, summed over the last axis."""
    z = (x - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z * z - log_std - 0.5 * jnp.log(2.0 * jnp.pi), axis=-1)


def tanh_gaussian_sample(mean, log_std, key):
    """Reparameterised sample `a = tanh(u)`, `u ~ N(mean, std)`, and its log-probability
    with the tanh change of variables (numerically stable form, as in SAC/Brax)."""
    u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
    log_prob = gaussian_log_prob(mean, log_std, u)
    log_prob -= jnp.sum(2.0 * (jnp.log(2.0) - u - jax.nn.softplus(-2.0 * u)), axis=-1)
    return jnp.tanh(u), log_prob


def score_apply(params, obs, action, **kw):
    """Fence score head `H(s, a) = softplus(MLP([s, a])) >= 0` (scalar per row)."""
    x = jnp.concatenate([obs, action], axis=-1)
    return jax.nn.softplus(mlp_apply(params, x, **kw))[..., 0]
