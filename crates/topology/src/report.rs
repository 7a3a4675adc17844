//! What a build found: face references, the problems it reports (non-manifold, non-conforming,
//! degenerate faces), counts and phase times.

use shellmarch_mesh::{unpack, ElemType};

/// A face of an element: packed record plus face index (VTK order).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct FaceRef {
    /// Packed record of the element.
    pub elem: u32,
    /// Face index in [`ElemType::faces`] order.
    pub face: u8,
}

impl FaceRef {
    pub fn elem_type(&self) -> ElemType {
        unpack(self.elem).0
    }
    pub fn index(&self) -> usize {
        unpack(self.elem).1 as usize
    }
}

/// A face with more than two elements on it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct NonManifoldFace {
    /// The face's local vertex ids, sorted.
    pub vertices: Vec<u32>,
    /// Every element face with that vertex set, in slot order.
    pub faces: Vec<FaceRef>,
}

/// A quad face whose vertices are covered by two triangle faces of other elements.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct NonConformingFace {
    pub quad: FaceRef,
    pub tris: [FaceRef; 2],
}

/// Time spent per phase, seconds.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PhaseSeconds {
    /// Extracting and keying faces.
    pub gather: f64,
    /// Sorting the keys.
    pub sort: f64,
    /// Matching runs, writing `neighbors`, checking non-conforming quads.
    pub matching: f64,
    /// Emitting the shell.
    pub shell: f64,
}

/// What [`build`] found.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TopologyReport {
    /// Element faces (slots in `neighbors`).
    pub faces: usize,
    /// Faces matched with exactly one other face (each pair counted once).
    pub interior_pairs: usize,
    /// Faces left at [`FACE_NONE`], all of which are in the shell.
    pub shell_faces: usize,
    /// Triangles in the shell.
    pub shell_tris: usize,
    /// Faces shared by more than two elements.
    pub nonmanifold: Vec<NonManifoldFace>,
    /// Quads covered by two triangles of other elements.
    pub nonconforming: Vec<NonConformingFace>,
    /// Faces with a repeated vertex, in slot order.
    pub degenerate_faces: Vec<FaceRef>,
    /// Wall time of [`build`].
    pub seconds: f64,
    pub phases: PhaseSeconds,
}

impl TopologyReport {
    /// No non-manifold, non-conforming or degenerate faces.
    pub fn is_clean(&self) -> bool {
        self.nonmanifold.is_empty()
            && self.nonconforming.is_empty()
            && self.degenerate_faces.is_empty()
    }
}
