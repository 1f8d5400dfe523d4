"""MeshFIM: tokenizer, samples, network, cached sampling, training (repair/fim)."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from configs import DataConfig, ModelConfig, TokenizerConfig
from polymesh import PolyMesh, save
from polymesh.graph import bfs_rings, is_connected, region_boundary_vertices
from repair.fim.data import (bfs_region, build_example, collate, context_of, percolation_region,
                             random_example)
from repair.fim.model import MeshFIM
from repair.fim.sample import Sampler
from repair.fim.tokenizer import (Example, Frame, apply_patch, decode, encode, pointer_targets,
                                  special_tokens, split_faces)
from repair.fim.train import to_torch, train

from conftest import cube_sphere, grid_plane, remove_faces, synthetic_corpus

SMALL = ModelConfig(d=64, d_tok=32, d_enc=32, n_head=2, n_face_layers=2, n_token_layers=1,
                    n_enc_layers=1, n_queries=16, max_ctx_faces=160, max_tgt_faces=64, levels=128)
DATA = DataConfig(n_points=128, min_faces=4, max_faces=10)
TOK = TokenizerConfig(bits=7)


def snapped(mesh: PolyMesh, frame: Frame) -> PolyMesh:
    """The mesh with every vertex moved to its quantization cell center (grid-aligned)."""
    return PolyMesh(frame.dequantize(frame.quantize(mesh.vertices)), mesh.faces)


def cycles(faces, vid_map=None):
    """Faces as rotation-normalized vertex cycles (winding kept), as a sorted list."""
    out = []
    for f in np.asarray(faces):
        f = [int(x) for x in f if x >= 0]
        if vid_map is not None:
            f = [vid_map[x] for x in f]
        k = f.index(min(f))
        out.append(tuple(f[k:] + f[:k]))
    return sorted(out)


def region_example(mesh, target, frame, w=3):
    context = np.concatenate(bfs_rings(mesh, target, w)[1:])
    bd = region_boundary_vertices(mesh, target)
    return encode(mesh.vertices, mesh.faces[context], mesh.faces[target], bd, frame), context


# --- tokenizer --------------------------------------------------------------------------------
@pytest.mark.parametrize("tri", [False, True])
def test_tokenize_detokenize_is_identity_on_grid_aligned_mesh(tri):
    base = cube_sphere(5)
    if tri:  # split every other quad into two triangles: a mixed mesh
        f = []
        for i, q in enumerate(base.faces):
            f += [[q[0], q[1], q[2], -1], [q[0], q[2], q[3], -1]] if i % 2 else [list(q)]
        base = PolyMesh(base.vertices, np.array(f))
    frame = Frame(np.zeros(3), 1.05, 128)
    mesh = snapped(base, frame)
    target = bfs_region(mesh, 7, 12)
    ex, context = region_example(mesh, target, frame)
    new_v, patch = decode(ex.tgt, ex, mesh.vertices)
    # interior vertices come back at exactly their (grid) coordinates, nothing else is new
    interior = np.setdiff1d(np.unique(mesh.faces[target][mesh.faces[target] >= 0]),
                            np.unique(mesh.faces[context][mesh.faces[context] >= 0]))
    assert len(new_v) == len(interior)
    lut = {tuple(np.round(mesh.vertices[v], 12)): v for v in interior}
    remap = {len(mesh.vertices) + i: lut[tuple(np.round(p, 12))] for i, p in enumerate(new_v)}
    remap.update({v: v for v in range(len(mesh.vertices))})
    assert cycles(patch, remap) == cycles(mesh.faces[target])


def test_context_vertices_are_reused_exactly_off_grid():
    """Off-grid input: the seam vertices of the patch ARE the input's context vertices."""
    mesh = cube_sphere(6)
    frame = Frame.region(mesh.vertices, TOK)
    target = bfs_region(mesh, 40, 9)
    ex, context = region_example(mesh, target, frame)
    new_v, patch = decode(ex.tgt, ex, mesh.vertices)
    bd = region_boundary_vertices(mesh, target)
    used = set(patch[patch >= 0].tolist())
    assert set(bd.tolist()) <= used                      # every boundary vertex is reused
    out = apply_patch(mesh, target, new_v, patch)
    keep = np.setdiff1d(np.arange(mesh.n_faces), target)
    assert np.array_equal(out.faces[:len(keep), :4], mesh.faces[keep])   # order and ids kept
    assert np.array_equal(out.vertices[:mesh.n_vertices], mesh.vertices)  # bit-exact coordinates


def test_blocks_are_canonical():
    mesh = cube_sphere(4)
    frame = Frame.region(mesh.vertices, TOK)
    ex, _ = region_example(mesh, bfs_region(mesh, 3, 10), frame)
    pad, _ = special_tokens(128)
    for blocks in (ex.ctx, ex.tgt):
        rows = [tuple(r) for r in blocks.tolist()]
        assert rows == sorted(rows) and len(set(rows)) == len(rows)        # bottom to top
        trip = blocks.reshape(-1, 4, 3)
        for t in trip:
            real = [tuple(v) for v in t.tolist() if v[0] != pad]
            assert real[0] == min(real)                                  # lowest vertex first


def test_ngons_split_into_quads_and_triangles():
    faces = np.array([[0, 1, 2, 3, 4, 5, -1], [0, 1, 2, 3, 4, 5, 6], [0, 1, 2, -1, -1, -1, -1]])
    f4, src = split_faces(faces)
    assert src.tolist() == [2, 0, 0, 1, 1, 1]          # 6-gon: 2 quads; 7-gon: 2 quads + 1 triangle
    assert f4.tolist() == [[0, 1, 2, -1], [0, 1, 2, 3], [0, 3, 4, 5],
                           [0, 1, 2, 3], [0, 3, 4, 5], [0, 5, 6, -1]]


# --- samples ----------------------------------------------------------------------------------
def test_percolation_region_is_connected_with_the_budget():
    mesh = cube_sphere(8)
    rng = np.random.default_rng(0)
    for p in (0.55, 0.85):
        r = percolation_region(mesh, 5, 30, p, rng)
        assert len(r) == 30 and len(set(r.tolist())) == 30 and is_connected(mesh, r)


def test_augmentation_moves_context_but_keeps_the_seam_shared():
    mesh = cube_sphere(6)
    rng = np.random.default_rng(1)
    target = bfs_region(mesh, 10, 8)
    context = context_of(mesh, target, 3, 160)
    ex, clouds = build_example(mesh, target, context, TOK, DataConfig(delta=0.02), 16, rng, augment=True)
    ptr = pointer_targets(ex, 128)
    # every boundary vertex of the target is still a pointer copy of a context candidate
    n_bd = len(region_boundary_vertices(mesh, target))
    assert int(((ptr >= 0) & (ptr < len(ex.cand))).sum()) >= n_bd
    assert clouds["pc_gt"].shape == (DataConfig().n_points, 3) and np.abs(clouds["pc_gt"]).max() <= 1.25


def one_batch(mesh=None, seed=0, n=1, pointer=True, order="sorted"):
    mesh = mesh or cube_sphere(6)
    rng = np.random.default_rng(seed)
    items = []
    while len(items) < n:
        ex = random_example(mesh, rng, TOK.override(order=order), DATA, SMALL.n_queries, SMALL.max_tgt_faces)
        if ex is not None:
            items.append(ex)
    return items, collate(items, 128, pointer=pointer)


@pytest.mark.parametrize("pointer, order", [(False, "sorted"), (True, "sorted"), (True, "front")])
def test_loss_mask_covers_exactly_target_and_eos(pointer, order):
    """In front order the grammar decides a face's first two corners, the PAD after a border
    block's [eos] and the last [eos]: those carry no label."""
    items, b = one_batch(mesh=grid_plane(5) if order == "front" else None, n=4, pointer=pointer, order=order)
    _, eos = special_tokens(128)
    Ft1 = b["tgt"].shape[1]
    lab = b["labels"].reshape(len(items), Ft1, 12)
    for i, (ex, _) in enumerate(items):
        ft = len(ex.tgt)
        expect = np.zeros((Ft1, 12), bool)
        expect[:ft] = True
        expect[ft, 0] = order == "sorted"
        if pointer:  # the two slots after a copied vertex's first token are determined by it
            expect[:ft] &= ~(b["copied"][i, :ft] & (np.arange(12) % 3 != 0))
        else:
            assert not b["copied"][i].any()
        if order == "front":
            expect[:ft, :6] = False
            border = ex.tgt[:, 6] == eos
            expect[:ft, 7:][border] = False
            assert np.array_equal(lab[i, :ft, 6][border], np.full(border.sum(), eos))
        assert np.array_equal(lab[i] != -100, expect)
        if order == "sorted":
            assert lab[i, ft, 0] == eos
    if order == "front":
        assert any((ex.tgt[:, 6] == eos).any() for ex, _ in items)     # border blocks were exercised
        assert np.array_equal(np.where(b["copied"][i, :ft], ex.tgt, lab[i, :ft]) * expect[:ft],
                              ex.tgt * expect[:ft]) or pointer


@pytest.mark.parametrize("mesh_kind", ["closed", "open", "triangles"])
def test_front_order_lays_every_target_face_once_from_the_fronts_lowest_edge(mesh_kind):
    """Replaying the blocks: each starts with the front's lowest edge (a border block exactly
    where that edge is on the mesh's own border), the faces are the target's with their
    winding, and the front is empty after the last block."""
    from polymesh.graph import grow, region_rim
    from repair.fim.tokenizer import edge_rank

    mesh = grid_plane(6) if mesh_kind == "open" else cube_sphere(5)
    if mesh_kind == "triangles":
        mesh = PolyMesh(mesh.vertices, np.concatenate([mesh.faces[:, [0, 1, 2]], mesh.faces[:, [0, 2, 3]]]))
    target = grow(mesh, [3 if mesh_kind == "open" else 40], 2)
    frame = Frame.region(mesh.vertices[np.unique(mesh.faces[target])], TokenizerConfig(bits=8))
    context = np.concatenate(bfs_rings(mesh, target, 3)[1:])
    ex = encode(mesh.vertices, mesh.faces[context], mesh.faces[target], region_boundary_vertices(mesh, target),
                frame, rim=region_rim(mesh, target), order="front")
    pad, eos = special_tokens(256)
    tok = [tuple(t) for t in frame.quantize(mesh.vertices).tolist()]
    used = np.unique(mesh.faces[target])
    assert len({tok[v] for v in used}) == len(used)        # one triple per vertex: faces compare exactly
    border = {(tok[a], tok[b]) for f in mesh.faces[target].tolist() for a, b in zip(f, f[1:] + f[:1])}
    front = {tuple(map(tuple, e)) for e in ex.front.reshape(-1, 2, 3).tolist()}
    assert len(front) == len(region_rim(mesh, target)) > 0
    faces, n_border = [], 0
    for blk in ex.tgt.tolist():
        vs = [tuple(blk[i:i + 3]) for i in range(0, 12, 3) if blk[i] < pad]
        assert (vs[0], vs[1]) == min(front, key=edge_rank)
        if blk[6] == eos:                                  # a border block: no face of the mesh beyond it
            assert (vs[1], vs[0]) in border and len(vs) == 2 and blk[7:] == [pad] * 5
            front.discard((vs[0], vs[1]))
            n_border += 1
            continue
        faces.append(vs)
        for e in zip(vs, vs[1:] + vs[:1]):
            front.symmetric_difference_update({e} if e in front else {(e[1], e[0])})
    assert not front
    assert (n_border > 0) == (mesh_kind == "open")
    want = [[tok[v] for v in f if v >= 0] for f in mesh.faces[target].tolist()]
    assert cycles_of(faces) == cycles_of(want)


def cycles_of(faces):
    """Polygons (lists of hashable corners) as rotation-normalized cycles, winding kept, sorted."""
    out = []
    for f in faces:
        k = f.index(min(f))
        out.append(tuple(f[k:] + f[:k]))
    return sorted(out)


# --- network ----------------------------------------------------------------------------------
@pytest.mark.parametrize("ctx_tokens", [False, True])
def test_changing_a_future_token_never_changes_an_earlier_logit(ctx_tokens):
    torch.manual_seed(0)
    m = MeshFIM(SMALL.override(ctx_tokens=ctx_tokens)).eval()
    _, b = one_batch(n=2)
    b = to_torch(b, "cpu")
    with torch.no_grad():
        base = m(b)
        n = int(b["n_tgt"][0])
        j, s = n // 2, 4
        b2 = {k: v.clone() for k, v in b.items()}
        b2["tgt"][0, j, s] = (b2["tgt"][0, j, s] + 5) % 128
        b2["tgt"][0, j + 1:] = 7
        out = m(b2)
    p = j * 12 + s
    fin = torch.isfinite(base[0])
    d = (base[0] - out[0]).abs().masked_fill(~fin, 0)
    assert float(d[:p + 1].max()) == 0.0          # positions up to the change: identical
    assert float(d[p + 1:].max()) > 0             # and the change is visible after it
    assert torch.equal(base[1], out[1])           # other samples untouched


def test_gate_starts_near_sigmoid_minus_4():
    torch.manual_seed(0)
    m = MeshFIM(SMALL).eval()
    _, b = one_batch(n=2)
    b = to_torch(b, "cpu")
    with torch.no_grad():
        z_hat, g = m.condition(b)
        z_gt = m.encoder(b["pc_gt"], b["q"])
    assert abs(float(g.mean()) - 1 / (1 + math.exp(4))) < 2e-3 and float(g.std()) < 2e-3
    assert torch.allclose(z_hat, z_gt * (1 - g[..., None]))
    assert float((z_hat - z_gt).abs().max()) < 0.03 * float(z_gt.abs().max())


@pytest.mark.parametrize("ctx_tokens, retries, pointer, order", [
    (False, 0, True, "sorted"), (True, 0, True, "sorted"), (True, 2, True, "sorted"),
    (False, 0, False, "sorted"), (False, 2, False, "sorted"), (False, 2, True, "front")])
def test_kv_cache_decoding_equals_full_recomputation(ctx_tokens, retries, pointer, order):
    """With retries, every face is drawn 3 times (no face can reach a share of 1.01) and the
    token cache is rewritten each time: the draws that stand still equal the full pass.  A
    model without the pointer (every vertex spelled out) decodes the same way, and so does the
    front order's grammar."""
    from repair.fim.surface import SurfaceCells

    torch.manual_seed(2)
    m = MeshFIM(SMALL.override(ctx_tokens=ctx_tokens, pointer=pointer)).eval()
    if pointer:
        with torch.no_grad():
            m.ptr_q.weight.mul_(30)     # make copies likely so the pointer path is exercised too
    items, b = one_batch(seed=3, n=1, order=order)
    ex, clouds = items[0]
    bt = to_torch(collate(items, 128, with_labels=False, pointer=pointer), "cpu")
    every_cell = SurfaceCells(np.arange(128 ** 3), 128, np.zeros((0, 3)), np.zeros((0, 3), np.int64))
    r = Sampler(m, face_retries=retries, face_on_share=1.01, order=order).generate(
        bt, k=1, temperature=0.0, max_faces=8, record=True, surface=every_cell if retries else None)[0]
    assert len(r["blocks"]) >= 2
    ex2 = Example(ex.ctx, ex.ctx_bdry, r["blocks"], ex.cand, ex.cand_bdry, ex.ctx_inc, ex.frame, ex.ctx_vid)
    with torch.no_grad():
        full = m(to_torch(collate([(ex2, clouds)], 128, with_labels=False, pointer=pointer), "cpu"))[0]
    nv = m.n_vocab
    n = len(r["blocks"]) * 12 + (1 if r["ended"] else 0)
    rec = r["logits"][:n]
    if pointer:
        ptr = pointer_targets(ex2, 128)
        nc, nt = len(ex.cand), int((ptr == -1).sum())
        cached = torch.cat([rec[:, :nv + nc], rec[:, nv + nc:nv + nc + nt]], 1)
    else:
        assert full.shape[1] == nv and rec.shape[1] == nv       # tokens only, no pointer choices
        cached = rec
    fin = torch.isfinite(full[:n])
    assert int(fin.sum()) > n * nv if pointer else bool(fin.all())
    assert float((cached - full[:n])[fin].abs().max()) < 1e-4


def test_sampled_blocks_obey_the_grammar():
    torch.manual_seed(4)
    m = MeshFIM(SMALL).eval()
    items, _ = one_batch(seed=5)
    bt = to_torch(collate(items, 128, with_labels=False), "cpu")
    pad, _ = special_tokens(128)
    for r in Sampler(m).generate(bt, k=4, temperature=1.0, max_faces=10, seed=1):
        rows = [tuple(x) for x in r["blocks"].tolist()]
        assert rows == sorted(rows) and len(set(rows)) == len(rows)   # strictly increasing
        sets = {frozenset(tuple(b[i:i + 3]) for i in range(0, 12, 3) if b[i] != pad) for b in rows}
        assert len(sets) == len(rows)                                 # no face twice, reversed or not
        for blk in r["blocks"].reshape(-1, 4, 3):
            real = [tuple(v) for v in blk.tolist() if v[0] != pad]
            assert len(real) >= 3 and len(set(real)) == len(real) and real[0] == min(real)
            assert all(v[0] == pad for v in blk.tolist()[len(real):])


@pytest.mark.parametrize("mesh_kind", ["closed", "open", "triangles"])
def test_front_grammar_accepts_the_true_target_token_by_token_and_then_only_eos(mesh_kind):
    """The sampler's front grammar and the tokenizer's front order agree: every token of the
    true target (copies through the pointer) is allowed where it comes, the first two corners
    of each face are the only choice there, and after the last block only [eos] is."""
    from repair.fim.sample import _Cand

    mesh = grid_plane(6) if mesh_kind == "open" else cube_sphere(6)
    if mesh_kind == "triangles":
        mesh = PolyMesh(mesh.vertices, np.concatenate([mesh.faces[:, [0, 1, 2]], mesh.faces[:, [0, 2, 3]]]))
    items, _ = one_batch(mesh=mesh, seed=7, n=3, order="front")
    torch.manual_seed(0)
    sampler = Sampler(MeshFIM(SMALL).eval(), order="front")
    pad, eos = special_tokens(128)
    n_border = 0
    for ex, clouds in items:
        bt = to_torch(collate([(ex, clouds)], 128, with_labels=False), "cpu")
        st = sampler._prefill(bt, 1, len(ex.tgt) + 1)
        c = _Cand(front=set(st.front))
        for j, blk in enumerate(ex.tgt.tolist()):
            for slot in range(12):
                ok = sampler._allowed_front(c, st, None)
                if slot < 6:
                    assert ok.sum() == 1                   # the front's lowest edge: no choice
                if c.forced:
                    choice = c.forced[0]
                elif slot % 3 == 0 and blk[slot] < pad and tuple(blk[slot:slot + 3]) in sampler._slots(c, st):
                    choice = sampler.L + 2 + sampler._slots(c, st)[tuple(blk[slot:slot + 3])]
                else:
                    choice = blk[slot]
                assert ok[choice], (j, slot)
                sampler._apply(c, choice, st.cand_tok, st.n_ctx, slot)
            assert c.cur == blk
            n_border += blk[6] == eos
            sampler._close_face(st, [c], j)
        ok = sampler._allowed_front(c, st, None)
        assert ok[eos] and ok.sum() == 1 and not c.front
    assert (n_border > 0) == (mesh_kind == "open")


def test_front_decoding_ends_only_welded_to_the_rim_and_open_only_at_its_border_blocks():
    """The shipped model decoded in front order (K = 6, sampled): every patch that ends,
    with the context around it, traverses no half-edge twice, uses no edge more than twice,
    and leaves open exactly the edges of its border blocks."""
    from repair.fim.train import load_checkpoint
    from repair.infill import DEFAULT_WEIGHTS

    m, cfgs, _ = load_checkpoint(DEFAULT_WEIGHTS)
    mesh = cube_sphere(6)
    rng = np.random.default_rng(11)
    pad, eos = special_tokens(256)
    sampler = Sampler(m, order="front")
    ended = 0
    for _ in range(2):
        ex, clouds = random_example(mesh, rng, cfgs["tokenizer"].override(order="front"), cfgs["data"], 64, 64)
        bt = to_torch(collate([(ex, clouds)], 256, with_labels=False), "cpu")
        ctx = [[tuple(b[i:i + 3]) for i in range(0, 12, 3) if b[i] < pad] for b in ex.ctx.tolist()]
        rim = [tuple(map(tuple, e)) for e in ex.front.reshape(-1, 2, 3).tolist()]
        for r in sampler.generate(bt, k=6, temperature=0.8, top_p=0.95, max_faces=2 * len(ex.tgt) + 8, seed=3):
            if not r["ended"]:
                continue
            ended += 1
            blocks = r["blocks"].tolist()
            faces = [[tuple(b[i:i + 3]) for i in range(0, 12, 3) if b[i] < pad] for b in blocks if b[6] != eos]
            border = {frozenset((tuple(b[:3]), tuple(b[3:6]))) for b in blocks if b[6] == eos}
            he = [e for f in faces for e in zip(f, f[1:] + f[:1])]
            he_all = he + [e for f in ctx for e in zip(f, f[1:] + f[:1])]
            assert len(set(he_all)) == len(he_all)                 # wound coherently with the context
            count: dict = {}
            for e in he_all:
                count[frozenset(e)] = count.get(frozenset(e), 0) + 1
            assert all(n <= 2 for n in count.values())
            assert {frozenset(e) for e in he + rim if count[frozenset(e)] == 1} == border
            assert border.isdisjoint({frozenset(e) for e in rim})    # a rim edge is never left open
    assert ended >= 3


def eos_hungry():
    """An untrained model that wants [eos] right away, one example and its batch."""
    torch.manual_seed(4)
    m = MeshFIM(SMALL).eval()
    with torch.no_grad():
        m.head.bias[-1] += 8.0
    items, _ = one_batch(seed=5)
    return m, items[0][0], to_torch(collate(items, 128, with_labels=False), "cpu")


def test_done_signal_ends_only_after_every_boundary_vertex_is_used():
    m, ex, bt = eos_hungry()
    bdry = {tuple(t) for t in ex.cand[ex.cand_bdry].tolist()}
    assert len(bdry) >= 3
    free = Sampler(m).generate(bt, k=4, temperature=1.0, max_faces=40, seed=1)
    assert all(r["ended"] and len(r["blocks"]) == 1 for r in free)       # it stops at once
    held = Sampler(m, cover_boundary=True).generate(bt, k=4, temperature=1.0, max_faces=40, seed=1)
    for r in held:
        used = set()
        for blk in r["blocks"].tolist():
            left = bdry - used
            assert not left or tuple(blk[:3]) <= min(left)   # never past an unused boundary vertex
            used |= {tuple(blk[i:i + 3]) for i in range(0, 12, 3)}
        assert not r["ended"] or bdry <= used       # [eos] came only once all were used
    assert sum(r["ended"] for r in held) >= 2


@pytest.mark.parametrize("tri", [False, True])
def test_the_true_target_closes_the_rim_and_no_part_of_it_does(tri):
    from repair.fim.sample import closes_hole, edge_counts
    mesh = cube_sphere(5)
    if tri:
        mesh = PolyMesh(mesh.vertices, np.concatenate([mesh.faces[:, [0, 1, 2]], mesh.faces[:, [0, 2, 3]]]))
    from polymesh.graph import grow
    target = grow(mesh, [40], 1 if not tri else 2)
    frame = Frame.region(mesh.vertices[np.unique(mesh.faces[target])], TokenizerConfig(bits=8))
    ex, _ = region_example(mesh, target, frame)
    items = [(ex, {k: np.zeros((128, 3), np.float32) for k in ("pc_gt", "pc_lp", "q", "q_lp")})]
    bt = to_torch(collate(items, 256, with_labels=False), "cpu")
    pad, _ = special_tokens(256)
    rim = Sampler(MeshFIM(SMALL.override(levels=256)), stop_when_closed=True)._rim(bt)
    bd = region_boundary_vertices(mesh, target)
    assert len(rim) == len(bd)                     # one closed rim loop: as many edges as vertices
    assert closes_hole(edge_counts(ex.tgt, pad), rim)
    for i in range(len(ex.tgt)):
        assert not closes_hole(edge_counts(np.delete(ex.tgt, i, 0), pad), rim)


# --- training ---------------------------------------------------------------------------------
def test_tiny_model_overfits_one_sample():
    # one thread, whatever an earlier test set (MeshFIMRepairer(threads=1)): the float sums'
    # order, and with it where 250-odd steps of training land, depends on the thread count
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        torch.manual_seed(0)
        m = MeshFIM(SMALL)
        _, b = one_batch(seed=7)
        b = to_torch(b, "cpu")
        opt = torch.optim.AdamW(m.parameters(), lr=3e-3)
        first = None
        for i in range(350):
            loss = m.loss(b)
            first = first if first is not None else float(loss.detach())
            opt.zero_grad()
            loss.backward()
            opt.step()
    finally:
        torch.set_num_threads(threads)
    assert first > 3.0 and float(loss.detach()) < 0.05


def small_spec(tmp_path, **train_cfg):
    """A model spec file: the SMALL model, 7-bit tokens, batch 4, 2 warm-up steps, no loader
    process, no periodic checkpoint, plus `train_cfg`."""
    spec = tmp_path / "small.json"
    spec.write_text(json.dumps({"base": "tiny", "model": {k: getattr(SMALL, k) for k in
                                ("d", "d_tok", "d_enc", "n_head", "n_face_layers", "n_token_layers",
                                 "n_queries")},
                                "data": {"n_points": 128, "max_faces": 10}, "tokenizer": {"bits": 7},
                                "train": {"batch": 4, "warmup": 2, "workers": 0, "ckpt_every": 0,
                                          **train_cfg}}))
    return spec


def test_resume_continues_the_same_loss_curve(tmp_path):
    data = synthetic_corpus(tmp_path)
    spec = small_spec(tmp_path, eval_every=3, eval_batches=1)
    train(str(spec), data, steps=6, out=tmp_path / "a.pt", log=tmp_path / "a.jsonl", progress=False)
    # an interrupted run: 3 steps of the same 6-step schedule, then --resume
    train(str(spec), data, steps=6, out=tmp_path / "b.pt", log=tmp_path / "b.jsonl", progress=False,
          stop_after=3)
    assert torch.load(tmp_path / "b.pt", weights_only=True)["step"] == 3
    train(None, data, resume=tmp_path / "b.pt", out=tmp_path / "b.pt", log=tmp_path / "b.jsonl",
          progress=False)
    a = [json.loads(x) for x in (tmp_path / "a.jsonl").read_text().splitlines()]
    b = [json.loads(x) for x in (tmp_path / "b.jsonl").read_text().splitlines()]
    assert [r["step"] for r in b] == list(range(1, 7))
    assert np.allclose([r["loss"] for r in a], [r["loss"] for r in b], rtol=1e-5, atol=1e-6)
    assert "val_loss" in a[2] and np.isclose(a[2]["val_loss"], b[2]["val_loss"], rtol=1e-5)
    ck = torch.load(tmp_path / "b.pt", weights_only=True)
    assert ck["step"] == 6


def test_resuming_from_exported_weights_warms_the_learning_rate_up_again(tmp_path):
    """Shipped weights carry no optimizer state: AdamW restarts with empty moments, so the
    learning rate ramps up again over `warmup` steps from the resumed step, then follows the
    schedule; a full checkpoint resumes on the schedule itself (the test above)."""
    from repair.fim.train import configs_from_dict, export_weights, lr_at
    data = synthetic_corpus(tmp_path)
    spec = small_spec(tmp_path, eval_every=0)
    train(str(spec), data, steps=4, out=tmp_path / "a.pt", progress=False)
    export_weights(tmp_path / "a.pt", tmp_path / "w.pt")
    train(None, data, steps=9, resume=tmp_path / "w.pt", out=tmp_path / "b.pt", log=tmp_path / "b.jsonl",
          progress=False)
    recs = [json.loads(x) for x in (tmp_path / "b.jsonl").read_text().splitlines()]
    cfg = configs_from_dict(torch.load(tmp_path / "b.pt", weights_only=True)["configs"])["train"]
    assert [r["step"] for r in recs] == list(range(5, 10))
    want = [lr_at(s, cfg, 9) * min(1.0, (s - 4 + 1) / 2) for s in range(4, 9)]
    assert np.allclose([r["lr"] for r in recs], want, rtol=1e-12)
    assert recs[0]["lr"] < lr_at(4, cfg, 9) and recs[-1]["lr"] == lr_at(8, cfg, 9)
    # the same weights go on in the front order (the model's shape is the checkpoint's)
    train(None, data, steps=6, resume=tmp_path / "w.pt", out=tmp_path / "c.pt", progress=False,
          overrides={"tokenizer": {"order": "front", "bits": 5}})
    cfgs = configs_from_dict(torch.load(tmp_path / "c.pt", weights_only=True)["configs"])
    assert cfgs["tokenizer"].order == "front" and cfgs["tokenizer"].bits == 7


def test_exported_weights_are_the_fp16_rounding_and_load_into_the_model(small_ckpt, tmp_path):
    from pipeline.cli import main
    from repair.fim.train import load_checkpoint
    assert main(["export", str(small_ckpt), str(tmp_path / "w.pt")]) == 0
    full = torch.load(small_ckpt, weights_only=True)
    w = torch.load(tmp_path / "w.pt", weights_only=True)
    assert w["opt"] is None and w["step"] == full["step"] and w["configs"] == full["configs"]
    assert all(v.dtype == torch.float16 for v in w["model"].values() if v.is_floating_point())
    model, _, _ = load_checkpoint(tmp_path / "w.pt")
    for k, v in model.state_dict().items():       # the fp32 model holds exactly the rounded weights
        ref = full["model"][k]
        assert v.dtype == ref.dtype
        assert torch.equal(v, ref.half().to(ref.dtype) if ref.is_floating_point() else ref), k
    assert main(["export", str(tmp_path / "missing.pt"), str(tmp_path / "x.pt")]) == 2


def varied_corpus(folder, n=40, seed=0):
    """n small meshes it has never seen: quad spheres, sheets and boxes, stretched, noisy, half
    of them triangulated."""
    folder.mkdir()
    rng = np.random.default_rng(seed)
    for i in range(n):
        m = cube_sphere(3 + i % 4) if i % 3 else grid_plane(5 + i % 5)
        v = m.vertices * rng.uniform(0.3, 2.0, 3) + rng.normal(0, 0.004, m.vertices.shape)
        f = m.faces
        if i % 2:
            f = np.concatenate([f[:, [0, 1, 2]], f[:, [0, 2, 3]]])
        save(PolyMesh(v, f), folder / f"unseen{i:02d}.obj")
    return folder


@pytest.mark.slow
def test_meshfim_train_tiny_cuts_the_loss_on_unseen_meshes(tmp_path):
    from pipeline.cli import main
    data = varied_corpus(tmp_path / "meshes")
    log = tmp_path / "log.jsonl"
    rc = main(["train", "--model", "tiny", "--data", str(data), "--steps", "60", "--out",
               str(tmp_path / "t.pt"), "--log", str(log), "--quiet", "--set", "train.workers=0"])
    assert rc == 0
    rows = [json.loads(x) for x in log.read_text().splitlines()]
    assert [r["step"] for r in rows] == list(range(1, 61))
    first = np.mean([r["loss"] for r in rows[:5]])
    last = np.mean([r["loss"] for r in rows[-10:]])
    assert last <= 0.8 * first, (first, last)
    model_ck = torch.load(tmp_path / "t.pt", weights_only=True)
    assert model_ck["step"] == 60 and model_ck["configs"]["tokenizer"]["bits"] == 8


def test_meshfim_train_takes_string_settings(tmp_path):
    """`--set` gives booleans, numbers and strings their own types: the checkpoint's configs
    hold lp_encoder 'off', frame 'mesh', pointer False and 2 warm-up steps as given."""
    from pipeline.cli import main
    data = varied_corpus(tmp_path / "meshes", n=4)
    rc = main(["train", "--model", "tiny", "--data", str(data), "--steps", "1", "--out", str(tmp_path / "t.pt"),
               "--quiet", "--set", "train.workers=0", "--set", "model.lp_encoder=off", "--set", "tokenizer.frame=mesh",
               "--set", "model.pointer=false", "--set", "train.warmup=2"])
    assert rc == 0
    cfg = torch.load(tmp_path / "t.pt", weights_only=True)["configs"]
    assert cfg["model"]["lp_encoder"] == "off" and cfg["tokenizer"]["frame"] == "mesh"
    assert cfg["model"]["pointer"] is False and cfg["train"]["warmup"] == 2


def test_paper_preset_is_the_papers_scale():
    from configs import load_preset
    cfgs = load_preset("paper")
    mc = cfgs["model"]
    assert (mc.d, mc.n_head, mc.n_face_layers + mc.n_token_layers) == (1536, 16, 24)
    with torch.device("meta"):
        m = MeshFIM(mc)
    n = sum(p.numel() for p in m.parameters())
    assert 5e8 < n < 1.5e9          # the same code at the paper's size (hundreds of millions)
    assert cfgs["data"].max_faces == 1200 and cfgs["data"].w == 3 and cfgs["data"].delta == 0.002


def test_shipped_weights_load_and_predict_unseen_meshes_far_better_than_chance():
    """The default model (repair/weights/meshfim-tiny.pt) loads with weights_only=True, stays
    small, and on samples from the bundled meshes (never trained on) its loss is a fraction of
    an untrained model's."""
    from repair.fim.train import evaluate, load_checkpoint
    from repair.infill import DEFAULT_WEIGHTS
    from repair.fim.data import StepDataset
    from conftest import SAMPLES
    assert DEFAULT_WEIGHTS.stat().st_size < 32 * 2 ** 20
    model, cfgs, ck = load_checkpoint(DEFAULT_WEIGHTS)
    assert ck["opt"] is None and ck["step"] >= 1000
    mc = cfgs["model"]
    ds = StepDataset(sorted((SAMPLES / "meshes").glob("*.obj")), cfgs["tokenizer"], cfgs["data"], 16,
                     mc.n_queries, mc.max_tgt_faces, seed=123, pointer=mc.pointer)
    batches = [ds[i] for i in range(2)]
    torch.manual_seed(0)
    trained = evaluate(model, batches, torch.device("cpu"), False)
    untrained = evaluate(MeshFIM(mc), batches, torch.device("cpu"), False)
    assert untrained > 4.5 and trained < 0.5 * untrained


# --- held to the reference surface (repair/fim/surface.py) ------------------------------------
def test_surface_cells_are_cells_the_surface_crosses_and_cover_its_area():
    from polymesh.proximity import distance_to_triangles
    from polymesh.sampling import sample_surface
    from polymesh.triangulate import triangulate
    from repair.fim.surface import SurfaceCells
    from repair.fim.tokenizer import _lex_key
    ref = cube_sphere(4, radius=0.9)
    fr = Frame.unit(TOK)
    lo, hi = np.array([-1.0, -1.0, 0.2]), np.array([1.0, 1.0, 1.0])
    cells = SurfaceCells.of(ref, fr, lo, hi)
    keys = set(cells.keys.tolist())
    pts, _ = sample_surface(ref, 200_000, 0)
    pts = pts[((pts >= lo) & (pts <= hi)).all(1)]
    hit = np.isin(_lex_key(fr.quantize(pts), 128), cells.keys)
    assert hit.mean() >= 0.995                                              # all but slivers
    L = 128
    tok = np.stack([cells.keys // (L * L), (cells.keys // L) % L, cells.keys % L], 1)
    d = distance_to_triangles(fr.dequantize(tok), ref.vertices, triangulate(ref)[0])
    assert d.max() <= np.sqrt(3) / 2 * fr.step() + 1e-9                     # and only crossed cells
    walked = {(y * L + x) * L + z for y in np.flatnonzero(cells.allowed([]))
              for x in np.flatnonzero(cells.allowed([y])) for z in np.flatnonzero(cells.allowed([y, x]))}
    assert walked == keys                                                   # the masks name exactly them


def test_sampler_holds_every_new_vertex_to_the_surface_cells():
    from repair.fim.surface import SurfaceCells
    from repair.fim.tokenizer import _lex_key
    torch.manual_seed(4)
    m = MeshFIM(SMALL).eval()
    items, _ = one_batch(seed=5)
    ex = items[0][0]
    bt = to_torch(collate(items, 128, with_labels=False), "cpu")
    ref = cube_sphere(6)
    cells = SurfaceCells.of(ref, ex.frame, np.full(3, -1.1), np.full(3, 1.1))
    keys = set(cells.keys.tolist())
    pad, _ = special_tokens(128)
    ctx = {tuple(t) for t in ex.cand.tolist()}

    def new_vertices(runs):
        out = [tuple(v) for r in runs for v in r["blocks"].reshape(-1, 3).tolist() if v[0] != pad]
        return [v for v in out if v not in ctx]

    free = new_vertices(Sampler(m).generate(bt, k=4, temperature=1.0, max_faces=10, seed=1))
    assert free and any(_lex_key(np.array(v), 128) not in keys for v in free)  # untrained: anywhere
    for redraws in (0, 2):                      # every draw of a face is held the same way
        held = new_vertices(Sampler(m, face_retries=redraws).generate(
            bt, k=4, temperature=1.0, max_faces=10, seed=1, surface=cells))
        assert held and all(int(_lex_key(np.array(v), 128)) in keys for v in held)


def test_face_share_counts_the_lattice_on_or_next_to_the_surface_cells():
    from repair.fim.surface import SurfaceCells
    from repair.fim.tokenizer import _lex_key

    plane = np.stack(np.meshgrid(np.arange(128), np.arange(128), indexing="ij"), -1).reshape(-1, 2)
    cells = SurfaceCells(_lex_key(np.c_[np.full(len(plane), 60), plane], 128), 128,
                         np.zeros((0, 3)), np.zeros((0, 3), np.int64))     # the slab y = 60
    tri = lambda y0, y1: np.array([[[y0, 10, 10], [y0, 40, 10], [y1, 10, 40]]], float)
    assert cells.face_share(tri(60, 60)) == 1.0
    assert cells.face_share(tri(61, 61)) == 1.0                       # next to the cells
    assert cells.face_share(tri(70, 70)) == 0.0
    assert 0.2 < cells.face_share(tri(60, 90)) < 0.4                  # leaves them a quarter of the way


def test_face_retries_change_nothing_when_no_face_is_off_the_surface():
    from repair.fim.surface import SurfaceCells

    torch.manual_seed(4)
    m = MeshFIM(SMALL).eval()
    items, _ = one_batch(seed=5)
    bt = to_torch(collate(items, 128, with_labels=False), "cpu")
    every_cell = SurfaceCells(np.arange(128 ** 3), 128, np.zeros((0, 3)), np.zeros((0, 3), np.int64))
    runs = [Sampler(m, face_retries=n, face_on_share=share).generate(
        bt, k=4, temperature=1.0, max_faces=10, seed=1, surface=every_cell) for n, share in ((0, 0.75), (3, 0.75))]
    assert all(np.array_equal(a["blocks"], b["blocks"]) for a, b in zip(*runs))
    redrawn = Sampler(m, face_retries=3, face_on_share=1.01).generate(
        bt, k=4, temperature=1.0, max_faces=10, seed=1, surface=every_cell)
    assert not all(np.array_equal(a["blocks"], b["blocks"]) for a, b in zip(runs[0], redrawn))


def test_onto_surface_moves_only_points_within_one_cell_and_lands_them_on_it():
    from repair.fim.surface import onto_surface
    ref = PolyMesh(np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float), np.array([[0, 1, 2, 3]]))
    p = np.array([[0.1, 0.2, 0.004], [0.3, -0.5, -0.007], [0.0, 0.0, 0.02], [2.0, 0.0, 0.0]])
    q = onto_surface(p, ref, 0.01)
    assert np.allclose(q[:2], p[:2] * [1, 1, 0], atol=1e-12)
    assert np.array_equal(q[2:], p[2:])


def _budget_breaches(blocks, ex, budget, pad, eos) -> int:
    """Replaying a front-order candidate: the faces that took new vertices when the faces left
    after them could no longer close the front (a front of L edges needs up to L - 2 faces)."""
    from repair.fim.sample import _block_dedges

    front = {(tuple(e[:3]), tuple(e[3:])) for e in ex.front.reshape(-1, 6).tolist()}
    known = {tuple(t) for t in ex.cand.tolist()}
    breaches = 0
    for i, blk in enumerate(blocks.tolist()):
        if blk[6] == eos:                   # a border block: its edge leaves the front
            front.discard((tuple(blk[0:3]), tuple(blk[3:6])))
            continue
        corners = [tuple(blk[3 * v:3 * v + 3]) for v in range(4) if blk[3 * v] != pad]
        new = [t for t in corners if t not in known]
        breaches += bool(new) and budget - i - 1 < len(front) + len(new) - 2
        known.update(corners)
        for a, b in _block_dedges(blk, pad):
            if (a, b) in front:
                front.discard((a, b))
            else:
                front.add((b, a))
    return breaches


def test_front_order_takes_no_new_vertex_past_the_face_budget_when_asked():
    """Front order, an untrained model drawing at temperature 1, a budget of the rim's length:
    with `close_in_budget` no face takes a new vertex once the faces left after it could not
    close the front any more (they must name front vertices); without it, faces do."""
    torch.manual_seed(5)
    m = MeshFIM(SMALL).eval()
    with torch.no_grad():
        m.ptr_q.weight.mul_(30)
    pad, eos = special_tokens(128)
    breaches = {True: 0, False: 0}
    for seed in (11, 12, 13):
        items, _ = one_batch(seed=seed, n=1, order="front")
        ex = items[0][0]
        bt = to_torch(collate(items, 128, with_labels=False), "cpu")
        budget = len(ex.front.reshape(-1, 6))
        for rule in (True, False):
            for r in Sampler(m, order="front", close_in_budget=rule).generate(bt, k=4, temperature=1.0,
                                                                              max_faces=budget, seed=3):
                assert len(r["blocks"]) <= budget
                breaches[rule] += _budget_breaches(r["blocks"], ex, budget, pad, eos)
    assert breaches[True] == 0 and breaches[False] > 0


def test_front_order_without_borders_lays_no_border_block():
    """With `borders=False` the front grammar never offers [eos] in a third corner's place: an
    untrained model that lays border blocks at temperature 1 lays none."""
    torch.manual_seed(5)
    m = MeshFIM(SMALL).eval()
    items, _ = one_batch(seed=11, n=1, order="front")
    bt = to_torch(collate(items, 128, with_labels=False), "cpu")
    _, eos = special_tokens(128)
    count = {}
    for borders in (True, False):
        out = Sampler(m, order="front").generate(bt, k=4, temperature=1.0, max_faces=12, seed=3, borders=borders)
        count[borders] = sum(int((r["blocks"][:, 6] == eos).sum()) for r in out if len(r["blocks"]))
    assert count[True] > 0 and count[False] == 0


def test_own_border_tells_a_sheets_edge_from_a_holes():
    """A target along a sheet's own edge (the reference has its rim there) has a border of its
    own; a target round a hole punched in the sheet, or in a closed sphere, has none."""
    from repair.infill import own_border

    plane = grid_plane(8)
    edge_faces = np.arange(8)                                  # the first column: on the sheet's edge
    assert own_border(plane, edge_faces, plane, 0.01)
    holed = remove_faces(plane, [27])
    ring = np.unique(np.concatenate([np.flatnonzero((holed.faces == v).any(1)) for v in plane.faces[27]]))
    assert not own_border(holed, ring, plane, 0.01)
    sphere = cube_sphere(6)
    holed = remove_faces(sphere, [40])
    ring = np.unique(np.concatenate([np.flatnonzero((holed.faces == v).any(1)) for v in sphere.faces[40]]))
    assert not own_border(holed, ring, sphere, 0.01)


def test_rim_borders_allow_a_border_block_only_along_the_references_rim():
    """The front grammar's border test (`infill.rim_borders`): an edge between two context
    vertices on the sheet's edge, or from one of them to a new vertex's cell on that edge, is
    along the reference's rim; an edge across the sheet's inside is not."""
    from types import SimpleNamespace

    from repair.fim.tokenizer import Frame
    from repair.infill import rim_borders

    plane = grid_plane(8)                      # x, y in [-0.8, 0.8]; vertex i * 9 + j at (xs[i], xs[j])
    frame = Frame(np.zeros(3), 1.0, 256)
    tok = lambda p: tuple(int(x) for x in np.floor((np.asarray(p)[[1, 0, 2]] + 1) / 2 * 256))  # noqa: E731
    corner, next_on_edge, inner = 0, 1, 40     # (-0.8, -0.8), (-0.8, -0.6), (0, 0)
    ex = SimpleNamespace(cand=np.array([tok(plane.vertices[v]) for v in (corner, next_on_edge, inner)]),
                         ctx_vid=np.array([corner, next_on_edge, inner]), frame=frame)
    ok = rim_borders(plane, ex, plane, 0.01)
    a, b, c = (tuple(t) for t in ex.cand.tolist())
    on_edge = tok([-0.8, -0.2, 0.0])           # a new vertex's cell on the sheet's edge x = -0.8
    assert ok(a, b) and ok(b, on_edge)
    assert not ok(a, c) and not ok(c, on_edge)
