#!/usr/bin/env python3
"""Boundary-layer test meshes built by another mesher (gmsh), written as VTU and PVTU.

A sphere-cone capsule (spherical nose, conical afterbody, flat base; axis x) in a far-field box.
On the body's surface mesh gmsh extrudes a boundary layer along the mesh normals
(`geo.extrudeBoundaryLayer`): triangles on the nose and the base become prisms (wedges), the
recombined quads of the cone become hexes. The far field between the layer's top and the box is
meshed with tets; gmsh closes the layer's quad tops with pyramids. Sizes grow from `h_wall`
(the first layer) and `h_body` on the body to `h_far` at the box: a strong size gradient.

Written with meshio (gmsh -> .msh -> meshio -> binary zlib VTU), as ParaView users get them:
  NAME.vtu        one piece; cell array `part` (gmsh's partition of each element, 1-based) and
                  point array `radius` (distance from the nose centre) to render
  NAME.pvtu       the same mesh partitioned by gmsh's partitioner (METIS), one piece per
                  partition: NAME_p<k>.vtu with point array `GlobalNodeId` (gmsh's node tag)
  NAME.json       counts per element type and per piece

Usage: make_bl.py NAME [--size small|medium|large] [--parts N] [--transition own|gmsh] [--out DIR]
  small   ~ 20-30 k elements   (committed)
  medium  ~ 50-60 k elements   (committed)
  large   ~ 1 M elements       (benchmarks only; not committed)
Deterministic for a given gmsh version (gmsh 4.15.2 wrote the committed files).
"""
import argparse
import json
import math
import os
import sys

import gmsh
import meshio
import numpy as np

SIZES = {
    # h_body: surface size on the body; h_far: at the box; layers: BL cells; h_wall: first cell
    # apex: pyramid height over the layer's top quads, times the quad's mean edge
    "small": dict(h_body=0.12, h_far=2.5, layers=4, h_wall=0.01, growth=1.6, apex=0.4),
    "medium": dict(h_body=0.082, h_far=2.0, layers=5, h_wall=0.005, growth=1.7, apex=0.4),
    "large": dict(h_body=0.022, h_far=0.8, layers=8, h_wall=0.001, growth=1.5, apex=0.4),
}

# VTK cell types of the volume elements meshio names.
# Sign of the extrusion heights that grows the layer outward (gmsh's normals of the revolved
# surfaces point into the body).
SIGN = -1.0

# The body's surfaces and the transition used (set by build).
BODY = []
TRANSITION = ["own"]

VOLUME = ("tetra", "pyramid", "wedge", "hexahedron")


def build(size, parts, transition="own"):
    p = SIZES[size]
    TRANSITION[:] = [transition]
    gmsh.initialize(["gmsh", "-v", "2"])
    gmsh.option.setNumber("General.NumThreads", 1)
    gmsh.option.setNumber("Mesh.RandomSeed", 1)
    gmsh.model.add("capsule")
    geo = gmsh.model.geo
    # Profile in the (x, y) plane, revolved about the x axis: nose arc (centre (1, 0), radius 1)
    # from the apex (0, 0) to the shoulder, cone to the base rim, base back to the axis.
    hb = p["h_body"]
    phi = math.radians(55.0)
    apex = geo.addPoint(0, 0, 0, hb)
    centre = geo.addPoint(1, 0, 0, hb)
    sh = geo.addPoint(1 - math.cos(phi), math.sin(phi), 0, hb)
    rim = geo.addPoint(2.6, 0.45, 0, hb)
    base = geo.addPoint(2.6, 0, 0, hb)
    nose = geo.addCircleArc(apex, centre, sh)
    cone = geo.addLine(sh, rim)
    disk = geo.addLine(rim, base)
    curves = [(1, nose), (1, cone), (1, disk)]
    surfs = {"nose": [], "cone": [], "disk": []}
    # Without lateral entities, revolve returns (top curve, surface) per input curve.
    gmsh.option.setNumber("Geometry.ExtrudeReturnLateralEntities", 0)
    for q in range(4):
        out = geo.revolve(curves, 0, 0, 0, 1, 0, 0, math.pi / 2)
        for ci, name in enumerate(("nose", "cone", "disk")):
            surfs[name].append(out[2 * ci + 1][1])
        curves = [out[2 * ci] for ci in range(3)]
    geo.removeAllDuplicates()
    for t in surfs["cone"]:
        geo.mesh.setRecombine(2, t)
    geo.synchronize()
    body = [s for s in gmsh.model.getEntities(2)]
    BODY[:] = body
    body_tags = [t for _, t in body]
    # Boundary layer along the mesh normals, outward from the body (negative heights: gmsh's
    # normals of these revolved surfaces point into the body).
    heights, h = [], 0.0
    for i in range(p["layers"]):
        h += p["h_wall"] * p["growth"] ** i
        heights.append(h)
    e = geo.extrudeBoundaryLayer(body, [1] * len(heights), [SIGN * x for x in heights], True)
    geo.synchronize()
    top = [x for x in e if x[0] == 2]
    # Far-field box.
    lo, hi = (-8.0, -7.0, -7.0), (14.0, 7.0, 7.0)
    pts = [geo.addPoint(x, y, z, p["h_far"]) for z in (lo[2], hi[2]) for y in (lo[1], hi[1]) for x in (lo[0], hi[0])]
    def L(a, b):
        return geo.addLine(pts[a], pts[b])
    # x edges, y edges, z edges
    ex = [L(0, 1), L(2, 3), L(4, 5), L(6, 7)]
    ey = [L(0, 2), L(1, 3), L(4, 6), L(5, 7)]
    ez = [L(0, 4), L(1, 5), L(2, 6), L(3, 7)]
    faces = [
        [ex[0], ey[1], -ex[1], -ey[0]],  # z lo
        [ex[2], ey[3], -ex[3], -ey[2]],  # z hi
        [ex[0], ez[1], -ex[2], -ez[0]],  # y lo
        [ex[1], ez[3], -ex[3], -ez[2]],  # y hi
        [ey[0], ez[2], -ey[2], -ez[0]],  # x lo
        [ey[1], ez[3], -ey[3], -ez[1]],  # x hi
    ]
    box = [geo.addPlaneSurface([geo.addCurveLoop(f)]) for f in faces]
    if transition == "gmsh":
        sl_box = geo.addSurfaceLoop(box)
        sl_top = geo.addSurfaceLoop([t for _, t in top])
        geo.addVolume([sl_box, sl_top])
    geo.synchronize()
    # Size field: grows with distance from the body.
    f = gmsh.model.mesh.field
    d = f.add("Distance")
    f.setNumbers(d, "SurfacesList", body_tags)
    f.setNumber(d, "Sampling", 40)
    th = f.add("Threshold")
    f.setNumber(th, "InField", d)
    f.setNumber(th, "SizeMin", hb)
    f.setNumber(th, "SizeMax", p["h_far"])
    f.setNumber(th, "DistMin", 0.05)
    f.setNumber(th, "DistMax", 6.0)
    f.setAsBackgroundMesh(th)
    gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
    gmsh.option.setNumber("Mesh.MeshSizeFromPoints", 0)
    gmsh.option.setNumber("Mesh.Algorithm3D", 1)
    gmsh.model.mesh.generate(3)
    if transition == "own":
        far_field(box, p)
    if parts > 1:
        gmsh.option.setNumber("Mesh.PartitionCreateTopology", 0)
        gmsh.option.setNumber("Mesh.PartitionCreatePhysicals", 0)
        gmsh.model.mesh.partition(parts)


def far_field(box, p):
    """Closes the layer's quad tops with pyramids and meshes the far field with tets.

    gmsh's own transition (Delaunay 3D on a boundary with quads, `--transition gmsh`) leaves a
    tet mesh that is not conforming: tets on the same side of a shared face, and faces shared by
    four tets (see README.md). Here each top quad gets a pyramid whose apex stands on the quad's
    centre along its normal (`apex` × the quad's mean edge); the far field is then meshed by
    gmsh's Delaunay 3D inside the closed triangulated surface of prism tops, pyramid sides and
    the box, a discrete volume."""
    tags, coord, _ = gmsh.model.mesh.getNodes()
    xyz = dict(zip((int(t) for t in tags), coord.reshape(-1, 3)))
    faces = {}
    nfaces = {6: [[0, 2, 1], [3, 4, 5], [0, 1, 4, 3], [1, 2, 5, 4], [2, 0, 3, 5]],
              5: [[0, 4, 7, 3], [1, 2, 6, 5], [0, 1, 5, 4], [3, 7, 6, 2], [0, 3, 2, 1], [4, 5, 6, 7]]}
    for dim, ent in gmsh.model.getEntities(3):
        for et, _, nodes in zip(*gmsh.model.mesh.getElements(dim, ent)):
            nv = {6: 6, 5: 8}[et]
            for c in nodes.reshape(-1, nv):
                for f in nfaces[et]:
                    k = tuple(sorted(int(c[j]) for j in f))
                    faces[k] = None if k in faces else [int(c[j]) for j in f]
    body_nodes = set()
    for dim, ent in BODY:
        nt, _, _ = gmsh.model.mesh.getNodes(dim, ent, includeBoundary=True)
        body_nodes.update(int(t) for t in nt)
    tops = [f for f in faces.values() if f is not None and not all(n in body_nodes for n in f)]
    next_tag = int(tags.max()) + 1
    tris, pyr, apex_nodes = [], [], []
    for f in tops:
        if len(f) == 3:
            tris.append(f)
            continue
        q = np.array([xyz[n] for n in f])
        c = q.mean(0)
        n = np.cross(q[2] - q[0], q[3] - q[1])
        n /= np.linalg.norm(n)
        edge = np.mean([np.linalg.norm(q[(k + 1) % 4] - q[k]) for k in range(4)])
        e = c + p["apex"] * edge * n
        xyz[next_tag] = e
        apex_nodes.append((next_tag, e))
        pyr.append(f + [next_tag])
        for k in range(4):
            tris.append([f[k], f[(k + 1) % 4], next_tag])
        next_tag += 1
    # Outward faces of the layer are the far field's inward faces; orientation is not needed
    # by the mesher. The box's surface mesh comes from its geo surfaces.
    s_in = gmsh.model.addDiscreteEntity(2)
    gmsh.model.mesh.addNodes(2, s_in, [t for t, _ in apex_nodes], np.concatenate([e for _, e in apex_nodes]) if apex_nodes else [])
    gmsh.model.mesh.addElementsByType(s_in, 2, [], np.array(tris, dtype=np.int64).ravel())
    v_pyr = gmsh.model.addDiscreteEntity(3)
    if pyr:
        gmsh.model.mesh.addElementsByType(v_pyr, 7, [], np.array(pyr, dtype=np.int64).ravel())
    v_far = gmsh.model.addDiscreteEntity(3, -1, [s_in] + box)
    gmsh.model.mesh.generate(3)


def volume_cells():
    """(type name, connectivity (0-based node index), element tag) of all 3D elements, and nodes."""
    tags, coord, _ = gmsh.model.mesh.getNodes()
    order = np.argsort(tags)
    tags = tags[order]
    xyz = coord.reshape(-1, 3)[order]
    index = {int(t): i for i, t in enumerate(tags)}
    names = {4: "tetra", 7: "pyramid", 6: "wedge", 5: "hexahedron"}
    cells = {}
    for dim, ent in gmsh.model.getEntities(3):
        et, etags, enodes = gmsh.model.mesh.getElements(dim, ent)
        for t, et_tags, nodes in zip(et, etags, enodes):
            name = names[t]
            nv = {"tetra": 4, "pyramid": 5, "wedge": 6, "hexahedron": 8}[name]
            conn = np.array([index[int(n)] for n in nodes], dtype=np.int64).reshape(-1, nv)
            cells.setdefault(name, []).append((conn, et_tags.astype(np.int64)))
    out = {}
    for name in VOLUME:
        if name in cells:
            c = np.concatenate([a for a, _ in cells[name]])
            t = np.concatenate([b for _, b in cells[name]])
            out[name] = (c, t)
    return tags, xyz, out


def element_partitions():
    """Element tag -> partition (1-based) after gmsh.model.mesh.partition."""
    part = {}
    for dim, ent in gmsh.model.getEntities(3):
        ps = gmsh.model.getPartitions(dim, ent)
        if len(ps) == 0:
            continue
        _, etags, _ = gmsh.model.mesh.getElements(dim, ent)
        for tt in etags:
            for t in tt:
                part[int(t)] = int(ps[0])
    return part


def for_meshio(cells):
    """meshio writes a wedge's nodes permuted by [0, 2, 1, 3, 5, 4] (it takes gmsh's prism order
    to be mirrored against VTK's). The layer's prisms in gmsh's own node order already have VTK's
    orientation (the normal of (0, 1, 2) points to vertex 3), so hand meshio the inverse
    permutation: the file then holds gmsh's order."""
    return [(k, c[:, [0, 2, 1, 3, 5, 4]] if k == "wedge" else c) for k, c in cells]


def write(name, out_dir, parts):
    tags, xyz, cells = volume_cells()
    part = element_partitions() if parts > 1 else {}
    # Keep only nodes used by volume elements.
    used = np.zeros(len(xyz), dtype=bool)
    for c, _ in cells.values():
        used[c.ravel()] = True
    remap = -np.ones(len(xyz), dtype=np.int64)
    remap[used] = np.arange(used.sum())
    xyz, tags = xyz[used], tags[used]
    cells = {k: (remap[c], t) for k, (c, t) in cells.items()}
    radius = np.linalg.norm(xyz - np.array([1.0, 0.0, 0.0]), axis=1)
    cell_blocks = [(k, c) for k, (c, _) in cells.items()]
    part_arr = [np.array([part.get(int(t), 1) for t in et], dtype=np.int32) for _, (_, et) in cells.items()]
    m = meshio.Mesh(xyz, for_meshio(cell_blocks), point_data={"radius": radius}, cell_data={"part": part_arr})
    meshio.write(os.path.join(out_dir, name + ".vtu"), m, binary=True, compression="zlib")
    info = {
        "writer": "gmsh %s (geo.extrudeBoundaryLayer, Delaunay 3D, METIS partitioner) + meshio %s"
        % (gmsh.__version__, meshio.__version__),
        "transition": TRANSITION[0],
        "points": int(len(xyz)),
        "cells": {k: int(len(c)) for k, (c, _) in cells.items()},
        "elements": int(sum(len(c) for c, _ in cells.values())),
        "pieces": [],
    }
    if parts > 1:
        pieces = []
        for k in range(1, parts + 1):
            blocks, pid = [], []
            for kind, (c, et) in cells.items():
                sel = part_arr[list(cells).index(kind)] == k
                if sel.any():
                    blocks.append((kind, c[sel]))
            used = np.zeros(len(xyz), dtype=bool)
            for _, c in blocks:
                used[c.ravel()] = True
            rm = -np.ones(len(xyz), dtype=np.int64)
            rm[used] = np.arange(used.sum())
            blocks = [(kind, rm[c]) for kind, c in blocks]
            fname = "%s_p%d.vtu" % (name, k)
            pm = meshio.Mesh(
                xyz[used],
                for_meshio(blocks),
                point_data={"radius": radius[used], "GlobalNodeId": tags[used].astype(np.int64)},
            )
            meshio.write(os.path.join(out_dir, fname), pm, binary=True, compression="zlib")
            pieces.append(fname)
            info["pieces"].append({"file": fname, "points": int(used.sum()),
                                   "cells": {kind: int(len(c)) for kind, c in blocks}})
        with open(os.path.join(out_dir, name + ".pvtu"), "w") as f:
            f.write('<?xml version="1.0"?>\n')
            f.write('<VTKFile type="PUnstructuredGrid" version="1.0" byte_order="LittleEndian" header_type="UInt32">\n')
            f.write('  <PUnstructuredGrid GhostLevel="0">\n')
            f.write('    <PPointData>\n')
            f.write('      <PDataArray type="Float64" Name="radius"/>\n')
            f.write('      <PDataArray type="Int64" Name="GlobalNodeId"/>\n')
            f.write('    </PPointData>\n')
            f.write('    <PPoints>\n      <PDataArray type="Float64" NumberOfComponents="3"/>\n    </PPoints>\n')
            for fname in pieces:
                f.write('    <Piece Source="%s"/>\n' % fname)
            f.write('  </PUnstructuredGrid>\n</VTKFile>\n')
    with open(os.path.join(out_dir, name + ".json"), "w") as f:
        json.dump(info, f, indent=1)
        f.write("\n")
    return info


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("name")
    ap.add_argument("--size", default="small", choices=sorted(SIZES))
    ap.add_argument("--parts", type=int, default=4)
    ap.add_argument("--transition", default="own", choices=["own", "gmsh"],
                    help="own: pyramids on the layer's quad tops, far field by Delaunay 3D inside "
                    "them (conforming); gmsh: gmsh's Delaunay 3D on the quads (not conforming)")
    ap.add_argument("--out", default=os.path.dirname(os.path.abspath(__file__)))
    a = ap.parse_args()
    build(a.size, a.parts, a.transition)
    info = write(a.name, a.out, a.parts)
    gmsh.finalize()
    print(json.dumps({k: info[k] for k in ("points", "cells", "elements")}))


if __name__ == "__main__":
    sys.exit(main())
