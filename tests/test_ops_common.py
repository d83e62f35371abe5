"""Properties every operator must have, run over the descriptions in op_specs."""
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import LAYOUTS, assert_close, layout_view, strided_variants
from op_specs import SPEC_IDS, SPECS, adversarial, differentiable_outputs, outputs

DTYPES = [torch.float32, torch.float64]
# 9 and 33 channels: the warp's pixel-major loops (from 8 channels), with padding channels.
SHAPES = [(2, 3, 7, 9), (1, 1, 5, 6), (2, 4, 1, 7), (2, 4, 6, 1), (1, 2, 17, 35), (2, 9, 7, 10), (1, 33, 4, 5)]
CHANNELS = [3, 9]   # below and above the warp's pixel-major threshold
parametrize_specs = pytest.mark.parametrize("spec", SPECS, ids=SPEC_IDS)


def _with_grad(args, spec):
    return [a.detach().clone().requires_grad_(i in spec.differentiable) for i, a in enumerate(args)]


def _grads(spec, fn, args, seeds=None):
    """Forward with fn, backward with fixed random output gradients; returns (outs, grads, seeds)."""
    leaves = _with_grad(args, spec)
    outs = differentiable_outputs(spec, fn(*leaves))
    seeds = seeds or [torch.randn_like(o) for o in outs]
    grads = torch.autograd.grad(outs, [leaves[i] for i in spec.differentiable], seeds, allow_unused=True)
    return outs, grads, seeds


@parametrize_specs
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("shape", SHAPES, ids=str)
def test_forward_and_gradients_match_reference(spec, dtype, shape):
    args = spec.make(*shape, dtype)
    outs, grads, seeds = _grads(spec, spec.call, args)
    ref_outs, ref_grads, _ = _grads(spec, spec.call_ref, args, seeds)
    for got, want in zip(outputs(spec.call(*args)), outputs(spec.call_ref(*args))):
        assert got.shape == want.shape and got.dtype == want.dtype
        assert_close(got, want)
    for got, want in zip(grads, ref_grads):
        assert_close(got, want, scale=10)  # sums of many products: allow a little more rounding


@parametrize_specs
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("C", CHANNELS)
def test_non_contiguous_inputs(spec, dtype, C):
    args = spec.make(2, C, 6, 8, dtype)
    expected = outputs(spec.call_ref(*args))
    for index, arg in enumerate(args):
        if arg.dim() == 4:
            variants = strided_variants(arg)
        else:  # K, T: matrices stored transposed
            variants = [("transposed", arg.transpose(1, 2).contiguous().transpose(1, 2))]
        for layout, variant in variants:
            if variant.is_contiguous():  # channels_last of a 1-channel tensor
                continue
            changed = list(args)
            changed[index] = variant
            for got, want in zip(outputs(spec.call(*changed)), expected):
                assert_close(got, want)
    # Batch-expanded (stride 0) inputs: one item repeated.
    one = [a[:1] for a in args]
    expanded = [a.expand(3, *a.shape[1:]) for a in one]
    for got, want in zip(outputs(spec.call(*expanded)), outputs(spec.call_ref(*[e.contiguous() for e in expanded]))):
        assert_close(got, want)


@parametrize_specs
@pytest.mark.parametrize("C", [2, 9])
def test_gradcheck_float64(spec, C):
    args = _with_grad(spec.make(2, C, 5, 6, torch.float64), spec)

    def fn(*tensors):
        return differentiable_outputs(spec, spec.call(*tensors))

    assert torch.autograd.gradcheck(fn, args, eps=1e-6, atol=1e-7, rtol=1e-5)


@parametrize_specs
def test_opcheck(spec):
    base = spec.make(2, 3, 5, 6, torch.float32)
    samples = []
    for need in [(), spec.differentiable, spec.differentiable[:1], spec.differentiable[1:]]:
        samples.append([a.detach().clone().requires_grad_(i in need) for i, a in enumerate(base)])
    for args in samples:
        torch.library.opcheck(spec.op, (*args, *(spec.extra if spec.op_extra is None else spec.op_extra)))


@parametrize_specs
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("C", [5, 9])
def test_bitwise_identical_for_1_and_2_threads_and_across_runs(spec, dtype, threads, C):
    # 2 x 48 rows of 64 pixels: more rows than the smallest chunk (grain) of every kernel's
    # parallel loop, so that 2 threads really split each of them (at (2, 5, 24, 40), warp's
    # gathers and both rigid-flow kernels ran as one chunk, and the test compared nothing).
    args = spec.make(2, C, 48, 64, dtype)
    results = []
    for n in (1, 2, 2):
        threads(n)
        outs, grads, seeds = _grads(spec, spec.call, args, results[0][2] if results else None)
        results.append((outs, grads, seeds))
    for outs, grads, _ in results[1:]:
        for a, b in zip(outs + grads, results[0][0] + results[0][1]):
            assert torch.equal(a, b)


@parametrize_specs
@pytest.mark.parametrize("shape", [(0, 3, 5, 6), (2, 3, 0, 6), (2, 3, 5, 0)], ids=str)
def test_empty_tensors(spec, shape):
    args = spec.make(*shape, torch.float32)
    outs, grads, _ = _grads(spec, spec.call, args)
    for got, want in zip(outputs(spec.call(*args)), outputs(spec.call_ref(*args))):
        assert got.shape == want.shape and got.numel() == 0
    for g, a in zip(grads, [args[i] for i in spec.differentiable]):
        assert g is None or g.shape == a.shape


@parametrize_specs
def test_double_backward_is_refused_clearly(spec):
    args = _with_grad(spec.make(1, 2, 4, 5, torch.float64), spec)
    outs = differentiable_outputs(spec, spec.call(*args))
    grads = torch.autograd.grad(sum(o.sum() for o in outs), [args[i] for i in spec.differentiable],
                                create_graph=True)
    with pytest.raises(RuntimeError, match="double backward .* not supported"):
        torch.autograd.grad(sum((g * g).sum() for g in grads if g is not None), args[spec.differentiable[0]])


@parametrize_specs
def test_bfloat16_is_computed_in_float32(spec):
    args = spec.make(2, 3, 6, 7, torch.float32)
    low = [a.to(torch.bfloat16) for a in args]
    expected = outputs(spec.call(*[a.float() for a in low]))
    for got, want in zip(outputs(spec.call(*low)), expected):
        assert got.dtype == torch.bfloat16
        assert torch.equal(got, want.to(torch.bfloat16))


@parametrize_specs
def test_other_devices_take_the_reference_path(spec):
    # The meta device stands in for a GPU: no C++ kernel runs, shapes come from the reference.
    args = [a.to("meta") for a in spec.make(2, 3, 6, 7, torch.float32)]
    for got, want in zip(outputs(spec.call(*args)), outputs(spec.call_ref(*[a.to("cpu") for a in spec.make(2, 3, 6, 7, torch.float32)]))):
        assert got.device.type == "meta" and got.shape == want.shape


def _finite_scale(tensors):
    """The largest finite magnitude among `tensors` (0 if none)."""
    return max([float(t[torch.isfinite(t)].abs().max()) for t in tensors if torch.isfinite(t).any()], default=0.0)


def _assert_agrees_where_reference_finite(got, want, truth, scale=0.0):
    """Where the reference `want` (same dtype) is finite, `got` is finite and close to
    `truth` (the reference evaluated in float64), norm-wise: huge inputs make sums
    cancel, and then only an error relative to the tensor's magnitude is meaningful.
    An exact 0 is also right where `truth` is below 1e-12 of `scale`, the magnitude of the
    terms the result is a sum of: there the exact value is 0 and `truth` is the rounding noise
    of the reference's sum (the flow gradient of a constant, e.g. expanded, image: our kernels
    subtract equal values, the reference adds up products of the image and the output
    gradient)."""
    finite = torch.isfinite(want)
    assert got.shape == want.shape
    assert torch.isfinite(got[finite]).all()
    got, truth = got[finite].double(), truth[finite]
    if truth.numel():
        tol = 10 * {torch.float32: 1e-5, torch.float64: 1e-10}[want.dtype]
        ok = (got - truth).abs() <= tol * (truth.abs() + truth.abs().max())
        ok |= (got == 0) & (truth.abs() <= 1e-12 * scale)
        assert ok.all(), (got[~ok][:5].tolist(), truth[~ok][:5].tolist())


def _fuzz_backward(spec, fn, bases, view_of, seeds):
    """Gradients with respect to the bases of the strided views (None where not needed)."""
    leaves = [b.detach().clone().requires_grad_(i in spec.differentiable) for i, b in enumerate(bases)]
    outs = differentiable_outputs(spec, fn(*[v(leaf) for v, leaf in zip(view_of, leaves)]))
    return torch.autograd.grad(outs, [leaves[i] for i in spec.differentiable], seeds, allow_unused=True)


def _output_gradient(out, layout, generator):
    """The gradient arriving from autograd: dense random, a stride-0 scalar as from
    out.sum(), or random values stored transposed."""
    if layout == "expanded":
        return torch.randn((), dtype=out.dtype, generator=generator).expand(out.shape)
    if layout == "transposed":
        return torch.randn(out.transpose(-1, -2).shape, dtype=out.dtype, generator=generator).transpose(-1, -2)
    return torch.randn(out.shape, dtype=out.dtype, generator=generator)


@parametrize_specs
@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    B=st.integers(0, 3), C=st.one_of(st.integers(0, 4), st.sampled_from([8, 9, 13])), H=st.integers(0, 9),
    W=st.integers(0, 20),
    dtype=st.sampled_from(DTYPES),
    magnitude=st.sampled_from([0.0, 1e-30, 0.5, 3.0, 40.0, 1e6, 1e30]),
    specials=st.booleans(),
    target=st.integers(0, 1),
    layouts=st.lists(st.sampled_from(LAYOUTS), min_size=3, max_size=3),
    grad_layout=st.sampled_from(["dense", "expanded", "transposed"]),
    seed=st.integers(0, 2**31 - 1),
)
def test_fuzz_against_reference(spec, B, C, H, W, dtype, magnitude, specials, target, layouts, grad_layout,
                                seed):
    """Random shapes (0 and 1 included), memory layouts of every input (permuted, sliced,
    expanded, overlapping), both dtypes, huge / tiny / NaN / inf values in one of the image-like
    inputs, and output gradients as autograd delivers them: forward and backward agree with
    the reference wherever it is finite (and are finite there)."""
    generator = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    magnitude = min(magnitude, spec.max_magnitude)
    args = adversarial(spec, B, C, H, W, dtype, magnitude, specials, generator, target)
    # Image-like (B, *, H, W) inputs take any layout; K and T (B, 3|4, 4) keep their values
    # (the reference inverts K), so they are only re-ordered, sliced or batch-expanded.
    bases, view_of = zip(*[layout_view(a, layout, generator, free_values=a.dim() == 4)
                           for a, layout in zip(args, layouts)])
    views = [v(b) for v, b in zip(view_of, bases)]
    views64 = [v(b.double()) for v, b in zip(view_of, bases)]
    truths = outputs(spec.call_ref(*views64))
    for got, want, truth in zip(outputs(spec.call(*views)), outputs(spec.call_ref(*views)), truths):
        _assert_agrees_where_reference_finite(got, want, truth, _finite_scale(truths))
    seeds = [_output_gradient(o, grad_layout, generator)
             for o in differentiable_outputs(spec, spec.call(*views))]
    grads = _fuzz_backward(spec, spec.call, bases, view_of, seeds)
    ref_grads = _fuzz_backward(spec, spec.call_ref, bases, view_of, seeds)
    truth_grads = _fuzz_backward(spec, spec.call_ref, [b.double() for b in bases], view_of,
                                 [g.double() for g in seeds])
    # Gradient terms: an output gradient times an input value, about (output x output gradient).
    scale = max(_finite_scale(truths) * _finite_scale(seeds),
                _finite_scale([g for g in truth_grads if g is not None]))
    for got, want, truth in zip(grads, ref_grads, truth_grads):
        _assert_agrees_where_reference_finite(got, want, truth, scale)
