//! The shell: every face with nothing across it, turned outward by the element's own
//! orientation and triangulated (quads by the global-id diagonal rule).

use rayon::prelude::*;
use shellmarch_mesh::{pack, split_quad, unpack, Cluster, ElemType, FACE_NONE};

/// One shell triangle: the int4 the shell BVH stores.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ShellTri {
    /// Local vertex ids, counter-clockwise seen from outside the cluster (outward normal by the
    /// right-hand rule).
    pub v: [u32; 3],
    /// Packed record ([`pack`]) of the element behind the triangle.
    pub rec: u32,
}
const _: () = assert!(std::mem::size_of::<ShellTri>() == 16);

/// The outward boundary of a cluster, triangulated.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Shell {
    /// Quad halves first, in pairs `(2k, 2k+1)`; then triangle faces.
    pub tris: Vec<ShellTri>,
    /// Which face (VTK order) of the element `tris[j].rec` triangle `j` lies on.
    pub face: Vec<u8>,
}

impl Shell {
    /// Whether triangle `j` is half of a quad face.
    pub fn is_quad_half(&self, j: usize) -> bool {
        let (t, _) = unpack(self.tris[j].rec);
        t.faces()[self.face[j] as usize].len() == 4
    }
    /// The whole element face triangle `j` lies on, outward (counter-clockwise seen from outside),
    /// and its vertex count (3 or 4): for a quad half the fourth vertex comes from the partner
    /// triangle `j ^ 1`. This is the entry face a marcher starting at triangle `j` holds.
    pub fn face_vertices(&self, j: usize) -> ([u32; 4], usize) {
        let v = self.tris[j].v;
        if !self.is_quad_half(j) {
            return ([v[0], v[1], v[2], u32::MAX], 3);
        }
        let p = self.tris[j ^ 1].v;
        if j & 1 == 0 {
            ([v[0], v[1], v[2], p[2]], 4) // [a b c] + [a c d]
        } else {
            ([v[0], p[1], v[1], v[2]], 4) // [a c d] + [a b c]
        }
    }
}

pub(crate) type ShellPart = (Vec<ShellTri>, Vec<u8>, Vec<ShellTri>, Vec<u8>);

pub(crate) fn build_shell(c: &Cluster, base: &[usize; 4], neighbors: &[u32]) -> Shell {
    let gid = &c.global_ids;
    const BLOCK: usize = 4096;
    let mut parts: Vec<ShellPart> = Vec::new();
    for t in ElemType::ALL {
        let n = c.elements.count(t);
        let nf = t.num_faces();
        let b = base[t as usize];
        let p: Vec<ShellPart> = (0..n.div_ceil(BLOCK))
            .into_par_iter()
            .map(|blk| {
                let mut part: ShellPart = Default::default();
                for i in blk * BLOCK..((blk + 1) * BLOCK).min(n) {
                    let nb = &neighbors[b + i * nf..b + (i + 1) * nf];
                    if !nb.contains(&FACE_NONE) {
                        continue;
                    }
                    let outward = !c.element_is_inverted(t, i);
                    let v = c.elements.vertices(t, i);
                    let rec = pack(t, i as u32);
                    for (f, face) in t.faces().iter().enumerate() {
                        if nb[f] != FACE_NONE {
                            continue;
                        }
                        let mut q = [0u32; 4];
                        for (d, &k) in q.iter_mut().zip(face.iter()) {
                            *d = v[k as usize];
                        }
                        let m = face.len();
                        if !outward {
                            q[..m].reverse();
                        }
                        if m == 4 {
                            for tri in split_quad(q, gid) {
                                part.0.push(ShellTri { v: tri, rec });
                                part.1.push(f as u8);
                            }
                        } else {
                            part.2.push(ShellTri {
                                v: [q[0], q[1], q[2]],
                                rec,
                            });
                            part.3.push(f as u8);
                        }
                    }
                }
                part
            })
            .collect();
        parts.extend(p);
    }
    let mut shell = Shell::default();
    for p in &parts {
        shell.tris.extend_from_slice(&p.0);
        shell.face.extend_from_slice(&p.1);
    }
    for p in &parts {
        shell.tris.extend_from_slice(&p.2);
        shell.face.extend_from_slice(&p.3);
    }
    shell
}
