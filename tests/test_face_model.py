"""The default face model: topology, metric template, rig, identity basis, regions, API."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stylespeaker.reconstruction import face_model as fmod
from stylespeaker.reconstruction.face_model import astronaut_texture, load_face_model

REQUIRED = [
    "jawOpen", "jawForward", "jawLeft", "jawRight", "mouthClose", "mouthFunnel", "mouthPucker",
    "mouthPressLeft", "mouthPressRight", "mouthRollUpper", "mouthRollLower", "mouthShrugUpper",
    "mouthShrugLower", "mouthStretchLeft", "mouthStretchRight", "mouthSmileLeft",
    "mouthSmileRight", "mouthFrownLeft", "mouthFrownRight", "mouthDimpleLeft",
    "mouthDimpleRight", "mouthUpperUpLeft", "mouthUpperUpRight", "mouthLowerDownLeft",
    "mouthLowerDownRight", "mouthLeft", "mouthRight", "cheekPuff", "cheekSquintLeft",
    "cheekSquintRight", "noseSneerLeft", "noseSneerRight", "browInnerUp", "browOuterUpLeft",
    "browOuterUpRight", "browDownLeft", "browDownRight", "eyeBlinkLeft", "eyeBlinkRight",
    "eyeSquintLeft", "eyeSquintRight", "eyeWideLeft", "eyeWideRight",
]


@pytest.fixture(scope="module")
def fm():
    return load_face_model()


def gap(v: torch.Tensor, a: int, b: int) -> float:
    return float(v[..., a, 1] - v[..., b, 1])


class TestTopology:
    def test_sizes(self, fm):
        assert fm.num_vertices == 468
        assert fm.faces.shape == (852, 3) and fm.faces.dtype == np.int32
        assert fm.faces.min() == 0 and fm.faces.max() == 467
        assert len(np.unique(fm.faces)) == 468  # every vertex is used

    def test_front_facing_orientation(self, fm):
        cos, _ = fm.triangle_check(fm.template)
        v = fm.template.numpy()
        f = fm.faces
        n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        # counter-clockwise seen from the viewer: most normals point toward +z
        assert (n[:, 2] > 0).mean() > 0.9
        assert torch.allclose(cos, torch.ones_like(cos), atol=1e-5)

    def test_every_edge_shared_by_at_most_two_triangles(self, fm):
        e = np.sort(np.concatenate([fm.faces[:, [0, 1]], fm.faces[:, [1, 2]],
                                    fm.faces[:, [2, 0]]]), axis=1)
        _, counts = np.unique(e, axis=0, return_counts=True)
        assert counts.max() == 2


class TestTemplate:
    def test_metric_scale(self, fm):
        v = fm.template.numpy()
        a = fm.arrays
        left = v[a.regions["eye_left"]].mean(0)
        right = v[a.regions["eye_right"]].mean(0)
        assert np.linalg.norm(left - right) == pytest.approx(0.0634, abs=1e-4)
        assert left[0] > 0 > right[0]  # subject's left is +x
        width, height, depth = v.max(0) - v.min(0)
        assert 0.12 < width < 0.16 and 0.14 < height < 0.20 and 0.06 < depth < 0.12

    def test_canonical_axes(self, fm):
        v = fm.template.numpy()
        assert v[10, 1] > v[1, 1] > v[152, 1]  # forehead above nose tip above chin
        assert v[1, 2] > v[:, 2].mean()  # nose tip toward the viewer
        assert np.allclose((v[fm.regions["eye_left"]].mean(0)
                            + v[fm.regions["eye_right"]].mean(0))[:2] / 2, 0, atol=5e-4)

    def test_symmetric(self, fm):
        v = fm.template.numpy()
        m = fm.arrays.mirror
        assert np.array_equal(m[m], np.arange(len(m)))
        assert np.allclose(v[m] * [-1, 1, 1], v, atol=1e-6)

    def test_neutral_mouth_closed_and_level(self, fm):
        v = fm.template
        assert 0 <= gap(v, 13, 14) < 0.001  # lips meet
        corners_y = float(v[[61, 291], 1].mean())
        mid_y = float(v[[13, 14], 1].mean())
        assert abs(corners_y - mid_y) < 0.002  # no photographed smile left

    def test_texture(self, fm):
        tex = astronaut_texture()
        assert tex.shape == (512, 512, 3) and tex.dtype == np.uint8
        uv = fm.arrays.uv
        assert uv.shape == (468, 2) and uv.min() >= 0 and uv.max() <= 1


class TestRig:
    def test_required_shapes(self, fm):
        assert fm.num_shapes >= 30
        missing = set(REQUIRED) - set(fm.shape_names)
        assert not missing

    def test_no_flipped_or_degenerate_triangles(self, fm):
        verts = fm.template + fm.shapes  # every shape alone at weight 1.0
        cos, ratio = fm.triangle_check(verts)
        worst = {fm.shape_names[k]: (float(cos[k].min()), float(ratio[k].min()))
                 for k in range(fm.num_shapes)}
        bad = {k: v for k, v in worst.items() if v[0] <= 0.05 or v[1] <= 0.05}
        assert not bad, bad

    def test_left_right_pairs_are_mirrors(self, fm):
        m = fm.arrays.mirror
        for k, name in enumerate(fm.shape_names):
            if name.endswith("Left"):
                d_l = fm.shapes[k].numpy()
                d_r = fm.shapes[fm.shape_index(name[:-4] + "Right")].numpy()
                assert np.allclose(d_l[m] * [-1, 1, 1], d_r, atol=1e-7), name

    def test_left_acts_on_subject_left(self, fm):
        v = fm.template.numpy()
        for name in ["mouthSmileLeft", "eyeBlinkLeft", "browOuterUpLeft", "cheekSquintLeft"]:
            d = np.linalg.norm(fm.shapes[fm.shape_index(name)].numpy(), axis=1)
            assert d[v[:, 0] > 0].sum() > 5 * d[v[:, 0] < 0].sum(), name

    def test_shapes_are_smooth(self, fm):
        # Neighbouring vertices move alike: displacement differences along edges stay a
        # fraction of the largest displacement (no spikes).
        e = np.concatenate([fm.faces[:, [0, 1]], fm.faces[:, [1, 2]], fm.faces[:, [2, 0]]])
        up, lo = set(fm.regions["upper_lip"]), set(fm.regions["lower_lip"])
        # upper and lower lip part physically: edges joining them may tear apart
        across = np.array([(a in up and b in lo) or (a in lo and b in up) for a, b in e])
        e = e[~across]
        d = fm.shapes.numpy()
        jump = np.linalg.norm(d[:, e[:, 0]] - d[:, e[:, 1]], axis=-1).max(1)
        peak = np.linalg.norm(d, axis=-1).max(1)
        assert (jump / peak).max() < 0.9

    def test_semantics(self, fm):
        t = fm.template
        def with_shape(name, w=1.0):
            c = torch.zeros(fm.num_shapes)
            c[fm.shape_index(name)] = w
            return fm(c)
        assert gap(with_shape("jawOpen"), 13, 14) > 0.015  # the mouth opens > 15 mm
        assert gap(with_shape("jawOpen", 0.5) + 0, 13, 14) < gap(with_shape("jawOpen"), 13, 14)
        assert float(with_shape("jawOpen")[152, 1] - t[152, 1]) < -0.012  # chin drops
        v = with_shape("mouthSmileLeft")
        assert float(v[291, 1] - t[291, 1]) > 0.003  # left corner rises
        assert abs(float(v[61, 1] - t[61, 1])) < 0.001
        pucker = with_shape("mouthPucker")
        assert float(pucker[291, 0] - pucker[61, 0]) < float(t[291, 0] - t[61, 0]) - 0.008
        assert float(pucker[0, 2] - t[0, 2]) > 0.005  # lips protrude
        blink = with_shape("eyeBlinkLeft")
        eye = fm.regions["eye_left"]
        h0 = float(t[eye, 1].max() - t[eye, 1].min())
        h1 = float(blink[eye, 1].max() - blink[eye, 1].min())
        assert h1 < 0.4 * h0  # the eye closes
        funnel = with_shape("mouthFunnel")
        assert gap(funnel, 13, 14) > 0.002


class TestIdentity:
    def test_plausible_speakers(self, fm):
        g = torch.Generator().manual_seed(0)
        ids = fm.sample_identity(64, g)
        v = fm.neutral(ids)
        cos, ratio = fm.triangle_check(v)
        assert cos.min() > 0 and ratio.min() > 0.2
        eyes_l = v[:, fm.regions["eye_left"]].mean(1)
        eyes_r = v[:, fm.regions["eye_right"]].mean(1)
        ipd = (eyes_l - eyes_r).norm(dim=-1)
        assert 0.052 < float(ipd.min()) and float(ipd.max()) < 0.075
        width = v[..., 0].max(1).values - v[..., 0].min(1).values
        assert float(width.std() / width.mean()) > 0.02  # speakers really differ

    def test_deterministic_sampling(self, fm):
        a = fm.sample_identity(3, torch.Generator().manual_seed(5))
        b = fm.sample_identity(3, torch.Generator().manual_seed(5))
        assert torch.equal(a, b)


class TestRegions:
    def test_regions(self, fm):
        r = fm.regions
        for name in ["lips", "inner_lips", "upper_lip", "lower_lip", "mouth", "jaw", "eyes",
                     "eyebrows", "nose", "upper_face", "stable", "face"]:
            assert len(r[name]) > 0, name
            assert r[name].max() < fm.num_vertices
        assert set(r["lips"]) <= set(r["mouth"])
        assert not set(r["upper_lip"]) & set(r["lower_lip"])
        assert 13 in r["upper_lip"] and 14 in r["lower_lip"]
        assert {13, 14} <= set(r["inner_lips"])
        assert not set(r["stable"]) & set(r["mouth"])  # pose anchors never include the mouth
        assert not set(r["upper_face"]) & set(r["lips"])


class TestAPI:
    def test_batched_broadcast(self, fm):
        c = torch.rand(2, 5, fm.num_shapes)
        assert fm(c).shape == (2, 5, fm.num_vertices, 3)
        ids = torch.zeros(2, 1, fm.num_identity)
        assert fm(c, identity=ids).shape == (2, 5, fm.num_vertices, 3)
        tmpl = fm.template + 0.001
        assert torch.allclose(fm(c, template=tmpl) - fm(c), torch.full((1,), 0.001), atol=1e-6)

    def test_dtype_and_device_agnostic(self, fm):
        m64 = load_face_model(dtype=torch.float64)
        c = torch.rand(3, fm.num_shapes, dtype=torch.float64)
        out = m64(c)
        assert out.dtype == torch.float64
        assert torch.allclose(out.float(), fm(c.float()), atol=1e-6)
        assert fm.template.dtype == torch.float32  # a new module each call; cache untouched

    def test_differentiable(self):
        m64 = load_face_model(dtype=torch.float64)
        c = torch.rand(2, m64.num_shapes, dtype=torch.float64, requires_grad=True)
        i = torch.rand(2, m64.num_identity, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda a, b: m64(a, identity=b)[:, :20], (c, i))

    def test_deterministic_build(self, fm):
        f1 = fm.arrays.fingerprint()
        fmod.build_face_model_arrays.cache_clear()
        assert fmod.build_face_model_arrays().fingerprint() == f1

    def test_unknown_shape(self, fm):
        with pytest.raises(KeyError, match="unknown shape"):
            fm.shape_index("tongueOut")
