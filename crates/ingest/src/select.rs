//! Which arrays of a file to decode, and into what: the plan built from [`crate::ReadOptions`].

use crate::assemble::RawArray;
use crate::{FieldSelection, IngestError, ReadOptions};
use shellmarch_mesh::{Association, Component, Field};
use std::path::Path;

/// Point arrays read as global vertex ids, in order of preference.
pub(crate) const ID_ARRAYS: [&str; 2] = ["vtkOriginalPointIds", "GlobalNodeId"];
/// Cell array marking ghost cells.
pub(crate) const GHOST_ARRAY: &str = "vtkGhostType";

/// One array a file offers.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct ArrayInfo {
    pub name: String,
    pub assoc: Association,
    pub components: usize,
}

/// What to do with each available array (indices into the list the plan was built from).
#[derive(Clone, Debug, Default)]
pub(crate) struct Plan {
    /// Per array: the fields to produce from it (`None` = all components).
    pub outputs: Vec<Vec<Option<Component>>>,
    pub ids: Option<usize>,
    pub ghost: Option<usize>,
    pub split: Option<usize>,
}

impl Plan {
    /// Whether array `i` has to be decoded at all.
    pub fn needed(&self, i: usize) -> bool {
        !self.outputs[i].is_empty()
            || self.ids == Some(i)
            || self.ghost == Some(i)
            || self.split == Some(i)
    }
}

pub(crate) fn plan(
    path: &Path,
    avail: &[ArrayInfo],
    opts: &ReadOptions,
) -> Result<Plan, IngestError> {
    let mut p = Plan {
        outputs: vec![Vec::new(); avail.len()],
        ..Default::default()
    };
    for name in ID_ARRAYS {
        if p.ids.is_none() {
            p.ids = avail
                .iter()
                .position(|a| a.assoc == Association::Point && a.name == name && a.components == 1);
        }
    }
    p.ghost = avail
        .iter()
        .position(|a| a.assoc == Association::Cell && a.name == GHOST_ARRAY);
    if let Some(by) = &opts.clusters_by {
        p.split = avail
            .iter()
            .position(|a| a.assoc == Association::Cell && &a.name == by);
        if p.split.is_none() {
            return Err(IngestError::MissingField {
                path: path.into(),
                what: "cell array (clusters_by)",
                name: by.clone(),
                available: avail
                    .iter()
                    .filter(|a| a.assoc == Association::Cell)
                    .map(|a| a.name.clone())
                    .collect(),
            });
        }
    }
    match &opts.fields {
        FieldSelection::None => {}
        FieldSelection::All => {
            for (i, _) in avail.iter().enumerate() {
                if Some(i) != p.ids && Some(i) != p.ghost {
                    p.outputs[i].push(None);
                }
            }
        }
        FieldSelection::Only(reqs) => {
            for r in reqs {
                let mut found = false;
                for (i, a) in avail.iter().enumerate() {
                    if a.name != r.name {
                        continue;
                    }
                    found = true;
                    if let Some(Component::Index(k)) = r.component {
                        if k >= a.components {
                            return Err(IngestError::BadComponent {
                                path: path.into(),
                                name: a.name.clone(),
                                components: a.components,
                                requested: format!("component {k}"),
                            });
                        }
                    }
                    if !p.outputs[i].contains(&r.component) {
                        p.outputs[i].push(r.component);
                    }
                }
                if !found {
                    return Err(IngestError::MissingField {
                        path: path.into(),
                        what: "field",
                        name: r.name.clone(),
                        available: avail.iter().map(|a| a.name.clone()).collect(),
                    });
                }
            }
        }
    }
    Ok(p)
}

/// The fields array `values` (of `info`) gives under the plan's outputs.
pub(crate) fn outputs(
    info: &ArrayInfo,
    outs: &[Option<Component>],
    values: Vec<f64>,
) -> Vec<RawArray> {
    let mut res = Vec::new();
    let full = Field {
        name: info.name.clone(),
        association: info.assoc,
        components: info.components,
        values,
    };
    for o in outs {
        let f = match o {
            None => full.clone(),
            Some(c) => match full.to_scalar(*c) {
                Some(f) => f,
                None => continue, // checked in `plan`
            },
        };
        res.push(RawArray {
            name: f.name,
            assoc: f.association,
            components: f.components,
            values: f.values,
        });
    }
    res
}
