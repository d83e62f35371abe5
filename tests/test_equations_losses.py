"""The full loss of EPC++ (every term, its value and its gradient) against a second, plain-PyTorch
implementation written from the equations (tests/equations.py), on a scene where the quantities
that the equations tell apart differ: two sources with their own poses (rotation and
translation), target and source depths that differ, flows that are not rigid, a mixed batch of
two, four scales with non-identity intrinsics, visibility masks with 0s, 1s and fractions and a
soft moving mask well inside (0, 1). Float64 throughout, tight tolerances."""
import pytest
import torch

import equations as eq
from epc import losses
from epc.geometry import pose_vec_to_mat
from epc.losses import LossWeights, snippet_losses
from op_specs import camera

B, H, W, SCALES = 2, 32, 48, 4
ALPHA_S = 0.3
NAMES = ("dvs", "fvs", "ds", "fs", "dc", "mc", "fc")
TOL = dict(rtol=1e-9, atol=1e-12)
GRAD_TOL = dict(rtol=1e-7, atol=1e-10)


def _image(generator, phase):
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    smooth = torch.stack([torch.sin(0.31 * xs + phase) * torch.cos(0.23 * ys), torch.cos(0.17 * xs - 0.29 * ys + phase),
                          torch.sin(0.41 * ys + 0.05 * xs * phase)])
    noise = torch.rand(B, 3, H, W, generator=generator, dtype=torch.float64)
    return (0.5 + 0.3 * smooth + 0.15 * (noise - 0.5)).clamp(0, 1)


def _poses():
    # The source cameras sit behind the target one (t_z > 0) and barely turn, so every rigid match
    # falls inside the source at every scale: the view-synthesis masks are V and S alone.
    vectors = [torch.tensor([[0.02, -0.01, 0.4, 0.004, -0.003, 0.005], [-0.01, 0.02, 0.5, -0.002, 0.004, 0.001]]),
               torch.tensor([[-0.015, 0.01, 0.3, -0.003, 0.002, -0.004], [0.01, -0.02, 0.6, 0.003, 0.001, -0.002]])]
    return [pose_vec_to_mat(v.double()) for v in vectors]


def make_scene(seed=0):
    g = torch.Generator().manual_seed(seed)
    target, sources = _image(g, 0.0), [_image(g, 0.7), _image(g, 1.9)]
    K = camera(B, H, W, torch.float64)
    K[1, 0, 0] *= 1.1     # the second item has its own intrinsics
    K[1, 1, 2] += 1.5

    def disp_pyramid():
        return [(0.25 + 0.25 * torch.rand(B, 1, H >> l, W >> l, generator=g, dtype=torch.float64)) for l in range(SCALES)]

    def flow_pyramid(sign):
        # Flows that are not rigid: a smooth swirl plus per-pixel noise, about 2 px at each scale.
        out = []
        for l in range(SCALES):
            h, w = H >> l, W >> l
            ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64),
                                    indexing="ij")
            swirl = torch.stack([torch.sin(0.4 * ys + l), torch.cos(0.3 * xs - l)])[None]
            out.append(sign * 1.2 * swirl + 1.5 * (torch.rand(B, 2, h, w, generator=g, dtype=torch.float64) - 0.5))
        return out

    disp_t = disp_pyramid()
    disp_s = [disp_pyramid(), disp_pyramid()]
    flows_ts = [flow_pyramid(1), flow_pyramid(-1)]
    flows_st = [flow_pyramid(-1), flow_pyramid(1)]
    return target, sources, disp_t, disp_s, flows_ts, flows_st, _poses(), K


def _leaves(scene):
    target, sources, disp_t, disp_s, flows_ts, flows_st, poses, K = scene
    disp_t = [d.clone().requires_grad_() for d in disp_t]
    disp_s = [[d.clone().requires_grad_() for d in pyr] for pyr in disp_s]
    flows_ts = [[f.clone().requires_grad_() for f in pyr] for pyr in flows_ts]
    flows_st = [[f.clone().requires_grad_() for f in pyr] for pyr in flows_st]
    poses = [T.clone().requires_grad_() for T in poses]
    flat = disp_t + [d for p in disp_s for d in p] + [f for p in flows_ts for f in p] + [f for p in flows_st for f in p] \
        + poses
    return (target, sources, disp_t, disp_s, flows_ts, flows_st, poses, K), flat


GROUPS = {"disp_t": range(0, 4), "disp_s": range(4, 12), "flow_ts": range(12, 20), "flow_st": range(20, 28),
          "poses": range(28, 30)}


def _grads(value, leaves):
    grads = torch.autograd.grad(value, leaves, retain_graph=True, allow_unused=True)
    return [torch.zeros_like(x) if g is None else g for g, x in zip(grads, leaves)]


@pytest.fixture(scope="module")
def computed():
    scene = make_scene()
    code_scene, code_leaves = _leaves(scene)
    weights = LossWeights.from_vector([1] * 7, cvs=0, cs=0, lr=0)
    _, terms = snippet_losses(*code_scene[:7], code_scene[7], weights, alpha_s=ALPHA_S)
    oracle_scene, oracle_leaves = _leaves(scene)
    expected = eq.snippet_terms(*oracle_scene, alpha_s=ALPHA_S)
    return scene, terms.as_dict(), code_leaves, expected, oracle_leaves


def test_the_scene_separates_what_the_equations_separate():
    target, sources, disp_t, disp_s, flows_ts, flows_st, poses, K = make_scene()
    for l in range(SCALES):
        K_l = eq.scaled_K(K, l)
        for s in range(2):
            p = eq.hmp(1 / disp_t[l], 1 / disp_s[s][l], flows_ts[s][l], flows_st[s][l], K_l, poses[s], ALPHA_S)
            V, S = p["visibility"], p["moving_mask"]
            assert (V == 1).any() and ((V > 0.05) & (V < 0.95)).any() and ((V == 0).any() or l == SCALES - 1)
            assert S[V > 0].mean() > 0.1 and S.max() < 0.99 and S.std() > 0.05
            assert torch.all(eq.inside(p["rigid_flow"]) == 1)   # every rigid match inside the source
            # p_sf leaves the image somewhere, so border and zero padding of D_s differ.
            assert (eq.inside(flows_ts[s][l]) == 0).any()
            assert (p["sampled_depth"] - 1 / disp_t[l]).abs().mean() > 0.3     # D_s(p_sf) far from D_t


@pytest.mark.parametrize("name", NAMES)
def test_each_term_equals_the_equation(computed, name):
    _, terms, _, expected, _ = computed
    torch.testing.assert_close(terms[name], expected[name], **TOL)
    assert expected[name] > 1e-3


@pytest.mark.parametrize("name", NAMES)
def test_each_term_has_the_gradient_of_the_equation(computed, name):
    """Value and gradient with respect to every input: this pins what is held fixed (the flow in
    L_dvs, L_dc, L_mc; the rigid flow in L_fc; S where it masks; V everywhere)."""
    _, terms, code_leaves, expected, oracle_leaves = computed
    got, want = _grads(terms[name], code_leaves), _grads(expected[name], oracle_leaves)
    for group, index in GROUPS.items():
        for k in index:
            torch.testing.assert_close(got[k], want[k], **GRAD_TOL, msg=lambda m: f"{name}, d/d{group}[{k}]: {m}")


# Which inputs each term differentiates: the rest are held fixed by the method (the source depth
# reaches L_dvs and L_mc only through S, a fixed mask).
READS = {"dvs": {"disp_t", "poses"}, "fvs": {"flow_ts", "flow_st"}, "ds": {"disp_t"},
         "fs": {"flow_ts", "flow_st"}, "dc": {"disp_t", "disp_s", "poses"}, "mc": {"disp_t", "poses"},
         "fc": {"flow_ts"}}


@pytest.mark.parametrize("name", NAMES)
def test_each_term_moves_exactly_the_inputs_the_method_trains_with_it(computed, name):
    _, terms, code_leaves, _, _ = computed
    got = _grads(terms[name], code_leaves)
    for group, index in GROUPS.items():
        norm = sum(float(got[k].abs().sum()) for k in index)
        assert (norm > 1e-8) == (group in READS[name]), (name, group, norm)


def test_the_total_is_the_paper_weighted_sum_of_the_equations(computed):
    scene, _, _, expected, _ = computed
    vector = [0.3, 0.7, 1.1, 1.3, 0.05, 0.25, 0.02]
    weights = LossWeights.from_vector(vector, cvs=0, cs=0, lr=0)
    total, _ = snippet_losses(*scene[:7], scene[7], weights, alpha_s=ALPHA_S)
    torch.testing.assert_close(total, sum(w * expected[n] for w, n in zip(vector, NAMES)), **TOL)


def test_flow_consistency_alone_matches_the_equation_in_value_and_gradient():
    # Stage 3b (L_fc the only depth-side term) takes a path without the HMP: same equation.
    scene = make_scene(1)
    code_scene, code_leaves = _leaves(scene)
    _, terms = snippet_losses(*code_scene[:3], None, *code_scene[4:7], code_scene[7],
                              LossWeights.from_vector([0, 0, 0, 0, 0, 0, 1], cvs=0, cs=0, lr=0), alpha_s=ALPHA_S)
    oracle_scene, oracle_leaves = _leaves(scene)
    expected = eq.snippet_terms(*oracle_scene, alpha_s=ALPHA_S)["fc"]
    torch.testing.assert_close(terms.fc, expected, **TOL)
    for k, (a, b) in enumerate(zip(_grads(terms.fc, code_leaves), _grads(expected, oracle_leaves))):
        torch.testing.assert_close(a, b, **GRAD_TOL, msg=lambda m: f"leaf {k}: {m}")


def test_terms_weighted_zero_are_not_computed(computed):
    scene = computed[0]
    total, terms = snippet_losses(*scene[:7], scene[7], LossWeights.from_vector([0, 1, 0, 0, 0, 0, 0], cvs=0, cs=0, lr=0),
                                  alpha_s=ALPHA_S)
    assert all(float(v) == 0 for n, v in terms.as_dict().items() if n != "fvs")
    torch.testing.assert_close(total, computed[3]["fvs"], **TOL)


# ------------------------------------------------------------------ stage 1: no flow yet

def _stage1_scene(num_sources):
    g = torch.Generator().manual_seed(5)
    target = _image(g, 0.3)
    sources = [_image(g, 1.0 + k) for k in range(num_sources)]
    K = camera(B, H, W, torch.float64)
    # Sideways motion: matches leave the image at the borders, so the modes differ there.
    vecs = [[0.3, 0.0, 0.05, 0.0, 0.01, 0.0], [-0.25, 0.02, -0.05, 0.01, 0.0, -0.01], [0.1, -0.05, 0.2, 0, 0, 0.02]]
    poses = [pose_vec_to_mat(torch.tensor([v, [x * 0.8 for x in v]], dtype=torch.float64)) for v in vecs[:num_sources]]
    disp = [(0.25 + 0.25 * torch.rand(B, 1, H >> l, W >> l, generator=g, dtype=torch.float64)).requires_grad_()
            for l in range(SCALES)]
    return target, sources, disp, poses, K


@pytest.mark.parametrize("mode", ["min", "inside_mean"])
@pytest.mark.parametrize("num_sources", [2, 3])
def test_stage_one_view_synthesis_is_the_equation(mode, num_sources):
    target, sources, disp, poses, K = _stage1_scene(num_sources)
    weights = LossWeights.from_vector([1, 0, 1, 0, 0, 0, 0], cvs=0, cs=0, lr=0)
    _, terms = snippet_losses(target, sources, disp, None, None, None, poses, K, weights, reprojection=mode)
    expected = eq.stage1_view_synthesis(target, sources, disp, poses, K, mode)
    torch.testing.assert_close(terms.dvs, expected, **TOL)
    for a, b in zip(torch.autograd.grad(terms.dvs, disp), torch.autograd.grad(expected, disp)):
        torch.testing.assert_close(a, b, **GRAD_TOL)
    ds = sum(2 ** l * eq.disparity_smoothness(disp[l], eq.area_down(target, l)) for l in range(SCALES))
    torch.testing.assert_close(terms.ds, ds, **TOL)


def test_stage_one_modes_differ_on_this_scene():
    target, sources, disp, poses, K = _stage1_scene(2)
    a = eq.stage1_view_synthesis(target, sources, disp, poses, K, "min")
    b = eq.stage1_view_synthesis(target, sources, disp, poses, K, "inside_mean")
    assert abs(float(a.detach() - b.detach())) > 0.01
    flow, _ = eq.rigid(1 / disp[0], K, poses[0])
    assert 0 < float(eq.inside(flow).mean()) < 1


# ------------------------------------------------------------------ smoothness, one number by hand

def test_second_order_edge_aware_smoothness_by_hand():
    # field O = x^2 along x (second difference 2 everywhere), image I with second difference
    # 0.1 along x in channel 0 only: weight exp(-10 * 0.1 / 3); along y both are zero.
    xs = torch.arange(6, dtype=torch.float64).view(1, 1, 1, 6).expand(1, 1, 4, 6)
    field = xs ** 2
    image = torch.zeros(1, 3, 4, 6, dtype=torch.float64)
    image[:, 0] = 0.05 * xs[0, 0] ** 2
    expected = 2 * torch.exp(torch.tensor(-10 * 0.1 / 3, dtype=torch.float64))
    torch.testing.assert_close(losses.edge_aware_smoothness(field, image), expected, **TOL)
    # The first-order option weighs by the image's first difference instead.
    first = 2 * torch.exp(-10 * (0.05 * (2 * torch.arange(1, 5, dtype=torch.float64) - 1)) / 3).mean()
    torch.testing.assert_close(losses.edge_aware_smoothness(field, image, edge_order=1), first, **TOL)


def test_disparity_and_flow_smoothness_by_hand():
    # disp = 1 + 0.1 x^2 over 5 columns: mean 1.6, second difference 0.2, flat image (weight 1).
    xs = torch.arange(5, dtype=torch.float64).view(1, 1, 1, 5).expand(1, 1, 3, 5)
    image = torch.full((1, 3, 3, 5), 0.5, dtype=torch.float64)
    torch.testing.assert_close(losses.disparity_smoothness(1 + 0.1 * xs ** 2, image),
                               torch.tensor(0.2 / (1.6 + 1e-7), dtype=torch.float64), **TOL)
    flow = torch.cat([3 * xs ** 2, -xs ** 2], 1)   # second differences 6 and -2
    torch.testing.assert_close(losses.flow_smoothness(flow, image), torch.tensor((6 + 2) / 2 / 20, dtype=torch.float64),
                               **TOL)


def test_masked_mean_and_flow_difference_by_hand():
    value = torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=torch.float64).view(1, 1, 2, 2)
    mask = torch.tensor([1.0, 0.5, 0.0, 0.25], dtype=torch.float64).view(1, 1, 2, 2)
    torch.testing.assert_close(losses.masked_mean(value, mask), torch.tensor(3.0 / (1.75 + 1e-7), dtype=torch.float64),
                               **TOL)
    a = torch.tensor([3.0, -4.0], dtype=torch.float64).view(1, 2, 1, 1)
    assert float(losses.flow_difference(a, torch.zeros_like(a))) == 7.0     # L1 over components, not 5


def test_pyramid_is_the_mean_of_each_block():
    image = torch.rand(2, 3, 16, 24, dtype=torch.float64)
    for s, level in enumerate(losses._pyramid(image, 4)):
        torch.testing.assert_close(level, eq.area_down(image, s), rtol=0, atol=1e-15)
    odd = torch.rand(1, 1, 9, 13, dtype=torch.float64)
    torch.testing.assert_close(losses._pyramid(odd, 2)[1], torch.nn.functional.adaptive_avg_pool2d(odd, (4, 6)),
                               rtol=0, atol=1e-15)


def test_depth_view_synthesis_samples_the_source_with_zero_padding():
    # The rigid matches of the last two columns leave the source; there V = 0 (the backward flow
    # carries nothing onto them), so they are masked either way, but their synthesised values
    # reach the 3x3 SSIM windows of the visible column next to them: zero padding, not border.
    g = torch.Generator().manual_seed(7)
    h, w = 16, 24
    target, source = torch.rand(2, 1, 3, h, w, generator=g, dtype=torch.float64)
    K = camera(1, h, w, torch.float64)
    T = torch.eye(4, dtype=torch.float64)[None].clone()
    T[0, :3, 3] = torch.tensor([0.5, 0.01, 0.1], dtype=torch.float64)
    disp_t = [torch.full((1, 1, h, w), 0.25, dtype=torch.float64)]
    disp_s = [[0.2 + 0.1 * torch.rand(1, 1, h, w, generator=g, dtype=torch.float64)]]
    flow_ts = [[torch.rand(1, 2, h, w, generator=g, dtype=torch.float64) - 0.5]]
    flow_st = [[torch.zeros(1, 2, h, w, dtype=torch.float64)]]
    flow_st[0][0][:, 0] = -2.0
    weights = LossWeights.from_vector([1, 0, 0, 0, 0, 0, 0], cvs=0, cs=0, lr=0)
    _, terms = snippet_losses(target, [source], disp_t, disp_s, flow_ts, flow_st, [T], K, weights, alpha_s=ALPHA_S)
    p = eq.hmp(1 / disp_t[0], 1 / disp_s[0][0], flow_ts[0][0], flow_st[0][0], K, T, ALPHA_S)
    outside = eq.inside(p["rigid_flow"]) == 0
    assert outside[..., -2:].all() and not outside[..., :-2].any()
    assert torch.all(p["visibility"][outside] == 0) and torch.all(p["visibility"][..., :-2] == 1)
    mask = p["visibility"] * (1 - p["moving_mask"])
    values = {pad: eq.masked_mean(eq.cost(target, eq.sample(source, p["rigid_flow"], pad)), mask)
              for pad in ("zeros", "border")}
    assert abs(float(values["zeros"] - values["border"])) > 5e-5   # the padding is visible at TOL
    torch.testing.assert_close(terms.dvs, values["zeros"], **TOL)


# ------------------------------------------------------------------ flow terms on the finest scales

def test_flow_terms_on_the_finest_scales_only():
    # flow_scales = 2: L_vs(F) and L_s(F) of scales 0 and 1 alone, the same numbers as the full loss
    # given those two scales.
    target, sources, _, _, flows_ts, flows_st, poses, K = make_scene()
    weights = LossWeights(dvs=0, fvs=1, ds=0, fs=1, dc=0, mc=0, fc=0)
    _, two = snippet_losses(target, sources, None, None, flows_ts, flows_st, poses, K, weights, flow_scales=2)
    _, want = snippet_losses(target, sources, None, None, [f[:2] for f in flows_ts], [f[:2] for f in flows_st], poses,
                             K, weights)
    _, four = snippet_losses(target, sources, None, None, flows_ts, flows_st, poses, K, weights)
    torch.testing.assert_close(two.fvs, want.fvs, **TOL)
    torch.testing.assert_close(two.fs, want.fs, **TOL)
    assert float(four.fs - two.fs) > 1e-3 and float(four.fvs - two.fvs) > 1e-3
