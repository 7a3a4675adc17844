//! Tiny synthetic structured meshes for tests and benchmarks (the real generator lives in
//! `shellmarch-generate`): an `nx × ny × nz` block of unit hexahedra, or the same block with
//! every cube split into the six Kuhn tetrahedra around its main diagonal (conforming across
//! cubes, all positively oriented). Global ids come from positions.

use rayon::prelude::*;
use shellmarch_mesh::Cluster;

fn grid_points(nx: usize, ny: usize, nz: usize) -> Vec<[f64; 3]> {
    let mut p = Vec::with_capacity((nx + 1) * (ny + 1) * (nz + 1));
    for z in 0..=nz {
        for y in 0..=ny {
            for x in 0..=nx {
                p.push([x as f64, y as f64, z as f64]);
            }
        }
    }
    p
}

/// The VTK-ordered corners of cube `(x, y, z)`.
fn cube(nx: usize, ny: usize, x: usize, y: usize, z: usize) -> [u32; 8] {
    let id = |x: usize, y: usize, z: usize| (x + (nx + 1) * (y + (ny + 1) * z)) as u32;
    [
        id(x, y, z),
        id(x + 1, y, z),
        id(x + 1, y + 1, z),
        id(x, y + 1, z),
        id(x, y, z + 1),
        id(x + 1, y, z + 1),
        id(x + 1, y + 1, z + 1),
        id(x, y + 1, z + 1),
    ]
}

fn cubes(nx: usize, ny: usize, nz: usize) -> impl IndexedParallelIterator<Item = [u32; 8]> {
    (0..nx * ny * nz)
        .into_par_iter()
        .map(move |c| cube(nx, ny, c % nx, (c / nx) % ny, c / (nx * ny)))
}

/// A block of `nx·ny·nz` unit hexahedra.
pub fn hex_block(nx: usize, ny: usize, nz: usize) -> Cluster {
    let mut c = Cluster::new(0);
    c.positions = grid_points(nx, ny, nz);
    c.elements.hexes = cubes(nx, ny, nz).collect();
    c.derive_global_ids_from_positions();
    c
}

/// The six Kuhn tetrahedra of a cube, as VTK hex corner indices: the paths 0 → 6 along the
/// cube's edges. Oriented positively.
pub const KUHN: [[usize; 4]; 6] = {
    // Corner index of (x, y, z) bits in VTK hex order.
    const C: [[usize; 2]; 4] = [[0, 4], [1, 5], [3, 7], [2, 6]]; // [(x,y)][z]
    const fn corner(x: usize, y: usize, z: usize) -> usize {
        C[x + 2 * y][z]
    }
    let mut out = [[0usize; 4]; 6];
    let axes: [[usize; 3]; 6] = [
        [0, 1, 2],
        [0, 2, 1],
        [1, 0, 2],
        [1, 2, 0],
        [2, 0, 1],
        [2, 1, 0],
    ];
    let mut k = 0;
    while k < 6 {
        let mut p = [0usize; 3];
        let mut tet = [corner(0, 0, 0), 0, 0, 0];
        let mut s = 0;
        while s < 3 {
            p[axes[k][s]] = 1;
            tet[s + 1] = corner(p[0], p[1], p[2]);
            s += 1;
        }
        // Odd permutations of the axes give negative tets: swap two vertices.
        let odd = k == 1 || k == 2 || k == 5;
        if odd {
            let t = tet[1];
            tet[1] = tet[2];
            tet[2] = t;
        }
        out[k] = tet;
        k += 1;
    }
    out
};

/// A block of `6·nx·ny·nz` tetrahedra (each unit cube split by [`KUHN`]).
pub fn tet_block(nx: usize, ny: usize, nz: usize) -> Cluster {
    let mut c = Cluster::new(0);
    c.positions = grid_points(nx, ny, nz);
    c.elements.tets = cubes(nx, ny, nz)
        .flat_map_iter(|h| {
            KUHN.iter()
                .map(move |k| [h[k[0]], h[k[1]], h[k[2]], h[k[3]]])
        })
        .collect();
    c.derive_global_ids_from_positions();
    c
}

/// A tet block with about `n` elements, cubic-ish.
pub fn tet_block_of(n: usize) -> Cluster {
    let side = ((n as f64 / 6.0).cbrt().round() as usize).max(1);
    tet_block(side, side, side)
}

#[cfg(test)]
mod tests {
    use super::*;
    use shellmarch_mesh::ElemType;

    #[test]
    fn kuhn_tets_are_positive_and_fill_the_cube() {
        let c = tet_block(1, 1, 1);
        let mut sum = 0.0;
        for i in 0..6 {
            let v = c.element_volume(ElemType::Tet, i);
            assert!((v - 1.0 / 6.0).abs() < 1e-15, "tet {i}: {v}");
            sum += v;
        }
        assert!((sum - 1.0).abs() < 1e-14);
        let h = hex_block(2, 1, 1);
        assert!((h.element_volume(ElemType::Hex, 1) - 1.0).abs() < 1e-15);
    }
}
