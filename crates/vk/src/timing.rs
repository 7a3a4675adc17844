//! GPU times of dispatches, for reports.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// GPU time of one dispatch.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Timing {
    /// The dispatch's label.
    pub label: String,
    /// Time between timestamps before and after the dispatch, in ms; `None` when the queue
    /// has no timestamps.
    pub gpu_ms: Option<f64>,
    /// Host time from submission to fence, in ms, for the whole submission this dispatch was in.
    pub submit_ms: f64,
}

impl Timing {
    /// GPU time if measured, else the host-side submission time.
    pub fn ms(&self) -> f64 {
        self.gpu_ms.unwrap_or(self.submit_ms)
    }
}

/// Per-stage timings, name → ms (summed when a name repeats), for a renderer's report.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Timings(pub BTreeMap<String, f64>);

impl Timings {
    /// Adds one dispatch's time under its label.
    pub fn add(&mut self, t: &Timing) {
        *self.0.entry(t.label.clone()).or_insert(0.0) += t.ms();
    }
    /// Sum of all stages.
    pub fn total_ms(&self) -> f64 {
        self.0.values().sum()
    }
}

impl<'a> FromIterator<&'a Timing> for Timings {
    fn from_iter<I: IntoIterator<Item = &'a Timing>>(iter: I) -> Self {
        let mut t = Timings::default();
        iter.into_iter().for_each(|x| t.add(x));
        t
    }
}
