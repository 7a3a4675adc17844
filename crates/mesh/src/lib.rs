//! # shellmarch-mesh — the data model every other crate shares
//!
//! A [`Mesh`] is a set of [`Cluster`]s. A cluster is one partition of a simulation mesh, the unit
//! that one rank renders without talking to anyone: f64 vertex positions, a global id per vertex
//! (so that clusters agree on seam vertices), element arrays per type in **VTK vertex order** with
//! `u32` indices local to the cluster, and named scalar fields on points or cells.
//!
//! Design choices:
//! - Elements are stored per type ([`Elements`]); the *element order* of a cluster is all tets,
//!   then pyramids, wedges, hexes. Cell fields are stored in that order.
//! - Vector fields are reduced to a scalar (component or magnitude) when they are read, because
//!   the renderer only ever needs one scalar per vertex or cell.
//! - Validation ([`Cluster::validate`]) *reports* and never fixes; [`Cluster::reorient_inverted`]
//!   is the explicit repair.
//! - Positions stay f64 on the host. What goes to a GPU is relative to an [`GpuFrame`] origin on a
//!   power-of-two grid, with positions snapped to a grid fine enough for f32, so a seam vertex
//!   gets the same f32 coordinates (plus origin) in every cluster.
//!
//! ```
//! use shellmarch_mesh::{Cluster, ElemType};
//! let mut c = Cluster::new(0);
//! c.positions = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
//! c.elements.tets.push([0, 1, 2, 3]);
//! c.derive_global_ids_from_positions();
//! let report = c.validate();
//! assert_eq!(report.inverted_total(), 0);
//! assert!((c.element_volume(ElemType::Tet, 0) - 1.0 / 6.0).abs() < 1e-15);
//! ```

mod elem;
mod frame;
pub mod ray;
mod reorder;
mod validate;

pub use elem::{pack, split_quad, unpack, ElemType, FACE_NONE};
pub use frame::GpuFrame;
pub use ray::{crossing, edge_pos, Crossing, RayFrame};
pub use reorder::{morton_code, Key as ReorderKey, Reordering};
pub use validate::{Orientation, TypeCounts, ValidationReport};

use serde::Serialize;

/// Where a cluster's global vertex ids came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum GlobalIdSource {
    /// Read from the file (`vtkOriginalPointIds`, `GlobalNodeId`, Fun3D's u64 ids).
    File,
    /// Derived from the exact bits of the f64 position, so coincident seam vertices agree.
    Position,
}

/// Whether a field lives on vertices or on elements.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Association {
    Point,
    Cell,
}

/// A field: `components` values per point (point fields) or per element in element order
/// (tets, pyramids, wedges, hexes; cell fields), interleaved. The renderer uses scalar fields;
/// readers reduce vectors with [`Field::to_scalar`] when asked for a component or the magnitude,
/// and keep all components for conversion and round trips.
#[derive(Clone, Debug, PartialEq)]
pub struct Field {
    pub name: String,
    pub association: Association,
    pub components: usize,
    pub values: Vec<f64>,
}

/// Which scalar to take from a vector field.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Component {
    Magnitude,
    Index(usize),
}

impl Field {
    /// A one-component field.
    pub fn scalar(name: impl Into<String>, association: Association, values: Vec<f64>) -> Field {
        Field {
            name: name.into(),
            association,
            components: 1,
            values,
        }
    }
    /// Number of tuples (points or cells).
    pub fn len(&self) -> usize {
        self.values.len() / self.components.max(1)
    }
    pub fn is_empty(&self) -> bool {
        self.values.is_empty()
    }
    /// The scalar field for a component or the magnitude; `None` if the index is out of range.
    /// A scalar field is returned unchanged for `Magnitude` and `Index(0)`.
    pub fn to_scalar(&self, c: Component) -> Option<Field> {
        let n = self.components.max(1);
        if n == 1 && matches!(c, Component::Magnitude | Component::Index(0)) {
            return Some(self.clone());
        }
        let values: Vec<f64> = match c {
            Component::Index(k) if k < n => self.values.chunks_exact(n).map(|t| t[k]).collect(),
            Component::Index(_) => return None,
            Component::Magnitude => self
                .values
                .chunks_exact(n)
                .map(|t| t.iter().map(|x| x * x).sum::<f64>().sqrt())
                .collect(),
        };
        Some(Field {
            name: self.name.clone(),
            association: self.association,
            components: 1,
            values,
        })
    }
    /// The (min, max) over finite values of the scalar (vectors: the magnitude), or `None`.
    pub fn range(&self) -> Option<(f64, f64)> {
        if self.components <= 1 {
            finite_range(&self.values)
        } else {
            finite_range(&self.to_scalar(Component::Magnitude)?.values)
        }
    }
}

/// (min, max) over the finite entries of `v`.
pub fn finite_range(v: &[f64]) -> Option<(f64, f64)> {
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    for &x in v {
        if x.is_finite() {
            lo = lo.min(x);
            hi = hi.max(x);
        }
    }
    (lo <= hi).then_some((lo, hi))
}

/// Element connectivity per type, VTK vertex order, indices local to the cluster.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Elements {
    pub tets: Vec<[u32; 4]>,
    pub pyramids: Vec<[u32; 5]>,
    pub wedges: Vec<[u32; 6]>,
    pub hexes: Vec<[u32; 8]>,
}

impl Elements {
    pub fn count(&self, t: ElemType) -> usize {
        match t {
            ElemType::Tet => self.tets.len(),
            ElemType::Pyramid => self.pyramids.len(),
            ElemType::Wedge => self.wedges.len(),
            ElemType::Hex => self.hexes.len(),
        }
    }
    pub fn total(&self) -> usize {
        ElemType::ALL.iter().map(|&t| self.count(t)).sum()
    }
    /// Vertex indices of element `i` of type `t`.
    pub fn vertices(&self, t: ElemType, i: usize) -> &[u32] {
        match t {
            ElemType::Tet => &self.tets[i],
            ElemType::Pyramid => &self.pyramids[i],
            ElemType::Wedge => &self.wedges[i],
            ElemType::Hex => &self.hexes[i],
        }
    }
    /// Appends an element given its type and vertex list (length must match the type).
    pub fn push(&mut self, t: ElemType, v: &[u32]) {
        match t {
            ElemType::Tet => self.tets.push(v.try_into().expect("tet has 4 vertices")),
            ElemType::Pyramid => self
                .pyramids
                .push(v.try_into().expect("pyramid has 5 vertices")),
            ElemType::Wedge => self
                .wedges
                .push(v.try_into().expect("wedge has 6 vertices")),
            ElemType::Hex => self.hexes.push(v.try_into().expect("hex has 8 vertices")),
        }
    }
    /// Offset of type `t` in element order.
    pub fn type_offset(&self, t: ElemType) -> usize {
        ElemType::ALL[..t as usize]
            .iter()
            .map(|&u| self.count(u))
            .sum()
    }
    /// Iterates `(type, index, vertices)` in element order.
    pub fn iter(&self) -> impl Iterator<Item = (ElemType, usize, &[u32])> + '_ {
        ElemType::ALL
            .into_iter()
            .flat_map(move |t| (0..self.count(t)).map(move |i| (t, i, self.vertices(t, i))))
    }
}

/// One partition of the mesh.
#[derive(Clone, Debug, PartialEq)]
pub struct Cluster {
    /// Cluster id, unique in the mesh; ties in depth order are broken by it.
    pub id: u32,
    pub positions: Vec<[f64; 3]>,
    /// Global id of every local vertex (same length as `positions`).
    pub global_ids: Vec<u64>,
    pub global_id_source: GlobalIdSource,
    pub elements: Elements,
    pub fields: Vec<Field>,
}

impl Cluster {
    pub fn new(id: u32) -> Self {
        Cluster {
            id,
            positions: Vec::new(),
            global_ids: Vec::new(),
            global_id_source: GlobalIdSource::Position,
            elements: Elements::default(),
            fields: Vec::new(),
        }
    }

    /// Sets `global_ids` from the exact bit patterns of the positions (a 64-bit mix), so that
    /// clusters cut from one mesh agree on seam vertices without any communication.
    pub fn derive_global_ids_from_positions(&mut self) {
        self.global_ids = self.positions.iter().map(position_id).collect();
        self.global_id_source = GlobalIdSource::Position;
    }

    pub fn field(&self, name: &str) -> Option<&Field> {
        self.fields.iter().find(|f| f.name == name)
    }

    /// Axis-aligned bounds `[xmin, ymin, zmin, xmax, ymax, zmax]` of the vertices, or `None`.
    pub fn bounds(&self) -> Option<[f64; 6]> {
        bounds_of(&self.positions)
    }

    /// Bytes held per structure, for reports.
    pub fn bytes(&self) -> Bytes {
        Bytes {
            positions: self.positions.len() * 24,
            global_ids: self.global_ids.len() * 8,
            elements: self.elements.tets.len() * 16
                + self.elements.pyramids.len() * 20
                + self.elements.wedges.len() * 24
                + self.elements.hexes.len() * 32,
            fields: self.fields.iter().map(|f| f.values.len() * 8).sum(),
        }
    }

    /// Positions of element `i` of type `t`.
    pub fn element_points(&self, t: ElemType, i: usize) -> ([[f64; 3]; 8], usize) {
        let v = self.elements.vertices(t, i);
        let mut p = [[0.0; 3]; 8];
        for (k, &vi) in v.iter().enumerate() {
            p[k] = self.positions[vi as usize];
        }
        (p, v.len())
    }

    /// Signed volume of an element (positive = VTK's orientation), see [`ElemType::signed_volume`].
    pub fn element_volume(&self, t: ElemType, i: usize) -> f64 {
        let (p, n) = self.element_points(t, i);
        t.signed_volume(&p[..n])
    }
}

/// Bytes per structure.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct Bytes {
    pub positions: usize,
    pub global_ids: usize,
    pub elements: usize,
    pub fields: usize,
}

impl Bytes {
    pub fn total(&self) -> usize {
        self.positions + self.global_ids + self.elements + self.fields
    }
    pub fn add(&mut self, o: &Bytes) {
        self.positions += o.positions;
        self.global_ids += o.global_ids;
        self.elements += o.elements;
        self.fields += o.fields;
    }
}

/// A set of clusters.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Mesh {
    pub clusters: Vec<Cluster>,
}

impl Mesh {
    pub fn points(&self) -> usize {
        self.clusters.iter().map(|c| c.positions.len()).sum()
    }
    pub fn count(&self, t: ElemType) -> usize {
        self.clusters.iter().map(|c| c.elements.count(t)).sum()
    }
    pub fn elements(&self) -> usize {
        self.clusters.iter().map(|c| c.elements.total()).sum()
    }
    pub fn bounds(&self) -> Option<[f64; 6]> {
        let mut b: Option<[f64; 6]> = None;
        for c in &self.clusters {
            if let Some(cb) = c.bounds() {
                b = Some(match b {
                    None => cb,
                    Some(a) => union_bounds(&a, &cb),
                });
            }
        }
        b
    }
    /// Range of a field over all clusters.
    pub fn field_range(&self, name: &str) -> Option<(f64, f64)> {
        let mut r: Option<(f64, f64)> = None;
        for c in &self.clusters {
            if let Some(fr) = c.field(name).and_then(Field::range) {
                r = Some(match r {
                    None => fr,
                    Some((a, b)) => (a.min(fr.0), b.max(fr.1)),
                });
            }
        }
        r
    }
    /// Names of fields present in any cluster, in first-seen order.
    pub fn field_names(&self) -> Vec<String> {
        let mut names: Vec<String> = Vec::new();
        for c in &self.clusters {
            for f in &c.fields {
                if !names.contains(&f.name) {
                    names.push(f.name.clone());
                }
            }
        }
        names
    }
    pub fn validate(&self) -> ValidationReport {
        let mut r = ValidationReport::default();
        for c in &self.clusters {
            r.merge(c.validate());
        }
        r
    }
    pub fn bytes(&self) -> Bytes {
        let mut b = Bytes::default();
        for c in &self.clusters {
            b.add(&c.bytes());
        }
        b
    }
}

pub fn bounds_of(p: &[[f64; 3]]) -> Option<[f64; 6]> {
    if p.is_empty() {
        return None;
    }
    let mut b = [
        f64::INFINITY,
        f64::INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::NEG_INFINITY,
        f64::NEG_INFINITY,
    ];
    for q in p {
        for k in 0..3 {
            if q[k].is_finite() {
                b[k] = b[k].min(q[k]);
                b[k + 3] = b[k + 3].max(q[k]);
            }
        }
    }
    Some(b)
}

pub fn union_bounds(a: &[f64; 6], b: &[f64; 6]) -> [f64; 6] {
    [
        a[0].min(b[0]),
        a[1].min(b[1]),
        a[2].min(b[2]),
        a[3].max(b[3]),
        a[4].max(b[4]),
        a[5].max(b[5]),
    ]
}

/// A 64-bit id from the exact bits of a position (splitmix64 over the three words). `-0.0` and
/// `0.0` are the same point and get the same id.
pub fn position_id(p: &[f64; 3]) -> u64 {
    let mut h: u64 = 0x9E37_79B9_7F4A_7C15;
    for &x in p {
        let x = if x == 0.0 { 0.0f64 } else { x };
        h ^= x.to_bits();
        h = splitmix64(h);
    }
    h
}

fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}
