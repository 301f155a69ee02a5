"""The grasp packet (Eq. 2) on scenes whose geometry is known exactly.

Analytic scene: a tilted plane n . P = d seen through K, so the depth of every pixel, the 3-D
point and the normal are known in closed form. Synthetic scene: a frame of affprobe.synth with
exact depth, labels and normals, fed as the "prediction" to test the packet math.
"""

from __future__ import annotations

import numpy as np
import pytest

from affprobe.taxonomy import AFFORDANCE_IDS
from segmentation.grasp import grasp_packet, grasp_packets, heaviest_component, mask_centroid

FX, FY, CX, CY = 525.0, 525.0, 40.0, 30.0
H, W = 60, 80


def plane_scene(normal=(0.25, -0.3, -0.92), d=-0.7):
    """Depth, normals [3, H, W] and the plane for n . P = d (n towards the camera)."""
    n = np.asarray(normal, dtype=np.float64)
    n /= np.linalg.norm(n)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - CX) / FX, (v - CY) / FY, np.ones_like(u)], axis=-1)
    depth = (d / (rays @ n)).astype(np.float32)
    normals = np.broadcast_to(n[:, None, None], (3, H, W)).astype(np.float32).copy()
    return depth, normals, n, d


def probs_with(class_name: str, mask: np.ndarray, value: float = 0.9) -> np.ndarray:
    probs = np.full((7, H, W), 0.05, np.float32)
    probs[AFFORDANCE_IDS[class_name] - 1][mask] = value
    return probs


def test_packet_on_a_tilted_plane_lies_on_the_plane_with_its_normal():
    depth, normals, n, d = plane_scene()
    mask = np.zeros((H, W), bool)
    mask[10:30, 20:50] = True
    packet = grasp_packet(
        probs_with("cut", mask), "cut", depth=depth, intrinsics=(FX, FY, CX, CY), normals=normals
    )
    assert packet.found and packet.class_id == 2 and packet.mask_pixels == mask.sum()
    u, v = packet.pixel
    assert mask[v, u]
    # Mean of a 20x30 block is (34.5, 19.5): the nearest pixel is one of the four around it.
    assert abs(u - 34.5) <= 0.5 and abs(v - 19.5) <= 0.5
    p = np.array(packet.point)
    expected = depth[v, u] * np.array([(u - CX) / FX, (v - CY) / FY, 1.0])
    np.testing.assert_allclose(p, expected, rtol=1e-6)
    assert abs(p @ n - d) < 1e-5  # on the plane, to float32 depth precision
    assert packet.depth_source == "pixel"
    np.testing.assert_allclose(packet.normal, n, atol=1e-6)
    assert np.dot(packet.normal, p) < 0  # faces the camera


def test_depth_hole_at_the_centroid_uses_the_window_median():
    depth, normals, n, d = plane_scene()
    mask = np.zeros((H, W), bool)
    mask[10:30, 20:50] = True
    clean = grasp_packet(
        probs_with("grasp", mask), "grasp", depth=depth, intrinsics=(FX, FY, CX, CY)
    )
    u, v = clean.pixel
    holed = depth.copy()
    holed[v - 1 : v + 2, u - 1 : u + 2] = 0.0  # a 3x3 hole: radius 1 finds nothing valid
    packet = grasp_packet(
        probs_with("grasp", mask), "grasp", depth=holed, intrinsics=(FX, FY, CX, CY)
    )
    assert packet.pixel == clean.pixel and packet.depth_source == "window-median"
    ring = depth[v - 2 : v + 3, u - 2 : u + 3][holed[v - 2 : v + 3, u - 2 : u + 3] > 0]
    assert packet.depth == pytest.approx(float(np.median(ring)), abs=1e-7)
    # The slope of this plane is under 1 mm per pixel: the point stays within 2 mm of it.
    assert abs(np.array(packet.point) @ n - d) < 2e-3


def test_hole_window_uses_only_mask_pixels():
    depth, _, _, _ = plane_scene()
    mask = np.zeros((H, W), bool)
    mask[20:23, 30:33] = True  # a 3x3 part
    holed = depth.copy()
    holed[mask] = 0.0  # no depth on the part at all; the background around it has depth
    packet = grasp_packet(
        probs_with("scoop", mask), "scoop", depth=holed, intrinsics=(FX, FY, CX, CY)
    )
    assert packet.found and packet.point is None and "no valid depth" in packet.message


def test_centroid_of_a_ring_lies_on_the_ring():
    v, u = np.mgrid[0:H, 0:W]
    r = np.hypot(u - 40, v - 30)
    ring = (r >= 12) & (r <= 15)
    assert not ring[30, 40]  # the plain mean is the hole in the middle
    cu, cv = mask_centroid(ring)
    assert ring[cv, cu]
    rows, cols = np.nonzero(ring)
    best = np.min((rows - rows.mean()) ** 2 + (cols - cols.mean()) ** 2)
    assert (cv - rows.mean()) ** 2 + (cu - cols.mean()) ** 2 == pytest.approx(best)


def test_a_small_confident_blob_outweighs_a_larger_faint_one():
    # 5x5 at 0.99 (mass 24.75) and 6x6 at 0.51 (mass 18.36): the joint mean of the 61 pixels is
    # nearer the larger blob, but the packet goes to the blob of the larger probability mass.
    probs = np.full((7, H, W), 0.05, np.float32)
    grasp = probs[AFFORDANCE_IDS["grasp"] - 1]
    grasp[28:33, 8:13] = 0.99
    grasp[27:33, 47:53] = 0.51
    packet = grasp_packet(probs, "grasp")
    u, v = packet.pixel
    assert 8 <= u <= 12 and 28 <= v <= 32
    assert (u, v) == (10, 30)  # the small blob's own centre
    assert packet.components == 2 and packet.part_pixels == 25 and packet.mask_pixels == 61


def test_false_positive_blobs_do_not_pull_the_point_off_the_part():
    # The part (8x8 at 0.9, mass 57.6) and three texture false positives (6x6 at 0.9, mass
    # 32.4 each): the joint mean lies nearest the middle false positive, the packet on the part.
    depth, normals, n, d = plane_scene()
    part = np.zeros((H, W), bool)
    part[26:34, 5:13] = True
    noise = np.zeros((H, W), bool)
    for top in (5, 27, 49):
        noise[top : top + 6, 60:66] = True
    mask = part | noise
    assert noise[tuple(reversed(mask_centroid(mask)))]  # the unweighted rule's pick
    packet = grasp_packet(probs_with("grasp", mask), "grasp", depth=depth,
                          intrinsics=(FX, FY, CX, CY), normals=normals)
    u, v = packet.pixel
    assert part[v, u] and abs(u - 8.5) <= 0.5 and abs(v - 29.5) <= 0.5
    assert packet.components == 4 and packet.part_pixels == 64
    assert abs(np.array(packet.point) @ n - d) < 1e-5


def test_components_are_8_connected_and_ties_go_to_the_larger_then_the_first():
    mask = np.zeros((H, W), bool)
    mask[0:3, 0:3] = mask[3:6, 3:6] = True  # touching at one corner: one component
    part, count = heaviest_component(mask, mask.astype(float))
    assert count == 1 and part.sum() == 18
    weights = np.zeros((H, W))
    for (r, c, side), value in (((10, 10, 2), 1.0), ((20, 20, 4), 0.25), ((40, 40, 2), 1.0)):
        weights[r : r + side, c : c + side] = value  # masses 4, 4 and 4; 4, 16 and 4 pixels
    mask = weights > 0
    part, count = heaviest_component(mask, weights)
    assert count == 3 and part.sum() == 16 and part[20, 20]
    mask[20:24, 20:24] = False
    part, _ = heaviest_component(mask, weights)
    assert part[10, 10] and not part[40, 40]


def test_a_single_convex_blob_keeps_the_mean_snapped_to_the_mask():
    v, u = np.mgrid[0:H, 0:W]
    disk = np.hypot(u - 33.2, v - 21.7) <= 9
    probs = probs_with("cut", disk)
    probs[AFFORDANCE_IDS["cut"] - 1][disk] += np.linspace(0, 0.09, disk.sum())  # uneven mass
    packet = grasp_packet(probs, "cut")
    assert packet.pixel == mask_centroid(disk) and packet.components == 1
    assert packet.part_pixels == packet.mask_pixels == disk.sum()


def test_empty_mask_gives_a_clear_answer():
    probs = np.full((7, H, W), 0.2, np.float32)
    probs[AFFORDANCE_IDS["pound"] - 1, 5, 5] = 0.5  # equal to tau: not above it
    packet = grasp_packet(probs, "pound")
    assert not packet.found and packet.pixel is None and packet.point is None
    assert "no pixel of 'pound' above tau=0.5" in packet.message and "0.500" in packet.message


def test_mask_uses_the_class_map_not_the_collapsed_labels():
    # Contain dominates everywhere, yet wrap-grasp above tau on the handle still has a packet.
    probs = np.full((7, H, W), 0.0, np.float32)
    probs[AFFORDANCE_IDS["contain"] - 1] = 0.95
    handle = np.zeros((H, W), bool)
    handle[40:50, 60:70] = True
    probs[AFFORDANCE_IDS["wrap-grasp"] - 1][handle] = 0.8
    packet = grasp_packet(probs, "wrap-grasp")
    assert packet.found and handle[packet.pixel[1], packet.pixel[0]]
    found = {p.task for p in grasp_packets(probs)}
    assert found == {"contain", "wrap-grasp"}


def test_bad_inputs_are_named():
    probs = np.zeros((7, H, W), np.float32)
    probs[0, 1, 1] = 1
    with pytest.raises(ValueError, match="unknown affordance 'slice'"):
        grasp_packet(probs, "slice")
    with pytest.raises(ValueError, match=r"depth: expected shape \[60, 80\]"):
        grasp_packet(probs, "grasp", depth=np.ones((5, 5)), intrinsics=(FX, FY, CX, CY))
    with pytest.raises(ValueError, match=r"normals: expected \[3, 60, 80\]"):
        grasp_packet(probs, "grasp", normals=np.ones((3, 5, 5)))
    with pytest.raises(ValueError, match=r"probabilities: expected \[7, H, W\]"):
        grasp_packet(probs[:3], "grasp")


# --- a synthetic scene with exact geometry (affprobe.synth) ------------------------------------


def depth_normal(depth: np.ndarray, k, u: int, v: int) -> np.ndarray:
    """Normal from central differences of the back-projected depth: -dP/du x dP/dv."""

    def point(uu: int, vv: int) -> np.ndarray:
        return float(depth[vv, uu]) * np.array([(uu - k.cx) / k.fx, (vv - k.cy) / k.fy, 1.0])

    n = -np.cross(point(u + 1, v) - point(u - 1, v), point(u, v + 1) - point(u, v - 1))
    return n / np.linalg.norm(n)


@pytest.mark.parametrize("category", ["mug", "knife", "spoon", "turner", "tenderizer", "pot"])
def test_packets_on_a_synthetic_tool_land_on_the_part_with_its_normal(category):
    from affprobe.synth import render_frame

    scene = render_frame(category, instance_seed=1, frame_seed=2, height=120, width=160)
    label, depth, normals, k = scene["label"], scene["depth"], scene["normals"], scene["intrinsics"]
    classes = [int(c) for c in np.unique(label) if c != 0]
    probs = np.zeros((7, *label.shape), np.float32)
    for c in classes:
        probs[c - 1][label == c] = 0.9  # the exact labels as the "prediction"
    packets = grasp_packets(probs, depth=depth, intrinsics=k, normals=normals)
    assert [p.class_id for p in packets] == classes
    checked = 0
    for packet in packets:
        u, v = packet.pixel
        assert label[v, u] == packet.class_id  # on the right part
        assert packet.depth_source == "pixel" and depth[v, u] > 0
        ray = np.array([(u - k.cx) / k.fx, (v - k.cy) / k.fy, 1.0])
        np.testing.assert_allclose(packet.point, depth[v, u] * ray, rtol=1e-6)
        np.testing.assert_allclose(packet.normal, normals[v, u], atol=1e-6)
        assert np.dot(packet.normal, packet.point) < 0  # faces the camera
        # Independent geometry: where no crease passes u_c (the depth normals of its 3x3
        # neighbours agree within 15 degrees), the normal matches the depth's to 1 degree.
        window = label[v - 2 : v + 3, u - 2 : u + 3]
        if not (window == packet.class_id).all():
            continue
        around = [depth_normal(depth, k, u + du, v + dv) for du in (-1, 0, 1) for dv in (-1, 0, 1)]
        spread = max(np.degrees(np.arccos(np.clip(a @ around[4], -1, 1))) for a in around)
        if spread > 15.0:
            continue
        angle = np.degrees(np.arccos(np.clip(around[4] @ np.array(packet.normal), -1, 1)))
        assert angle < 1.0
        checked += 1
    assert checked >= 1
