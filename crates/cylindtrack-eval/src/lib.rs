//! Evaluation: HOTA, CLEAR, Identity (as TrackEval computes them) and BCIC
//! (as the paper's supplement defines it), over MOTChallenge files; and
//! [`io`], the MOTChallenge readers and writers the command line uses.
//!
//! The pipeline is TrackEval's: [`mot`] reads the files, [`data`] matches
//! GT and predictions frame by frame into a [`SequenceData`] (similarity
//! matrices, relabelled ids, optional MOTChallenge preprocessing), and each
//! metric module is a pure function from that matched data to numbers, with
//! a `combine` that merges sequences the way TrackEval's
//! `combine_sequences` does. Every matching goes through [`lsap`], which
//! breaks ties as scipy does, so counts agree with TrackEval exactly
//! (the service's `tests/eval_trackeval_parity.rs` checks them against the PyPI package).
//!
//! Options beyond TrackEval's defaults:
//! - [`Similarity::WrapAware`] replaces planar IoU by HPV-IoU in every
//!   metric, so a target split by the 360-degree seam still matches. Off by
//!   default because the published numbers use planar IoU.
//! - [`Preproc`] turns on TrackEval's MOTChallenge preprocessing
//!   (distractor classes); off by default.

pub mod bcic;
pub mod clear;
pub mod data;
pub mod error;
pub mod fleet;
pub mod hota;
pub mod identity;
pub mod io;
pub mod lsap;
pub mod mot;
pub mod numeric;
pub mod parallel;

pub use bcic::{Bcic, BcicParams};
pub use clear::Clear;
pub use data::{Preproc, SequenceData, Similarity, Timestep};
pub use error::{Error, Result};
pub use hota::Hota;
pub use identity::Identity;
pub use mot::RawSequence;

/// How to evaluate.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalOptions {
    pub similarity: Similarity,
    pub preproc: Option<Preproc>,
    pub bcic: BcicParams,
    /// Extra BCIC window radii to report (the paper's sweep is
    /// [`bcic::SWEEP_DELTAS`]); empty for none.
    pub bcic_sweep: Vec<u64>,
}

impl Default for EvalOptions {
    fn default() -> Self {
        Self { similarity: Similarity::Planar, preproc: None, bcic: BcicParams::default(), bcic_sweep: Vec::new() }
    }
}

/// All metrics of one sequence, or of several combined.
#[derive(Debug, Clone, PartialEq)]
pub struct Metrics {
    pub name: String,
    pub hota: Hota,
    pub clear: Clear,
    pub identity: Identity,
    pub bcic: Bcic,
    /// `(delta, BCIC)` for each radius of [`EvalOptions::bcic_sweep`].
    pub bcic_sweep: Vec<(u64, Bcic)>,
}

/// Evaluates one prepared sequence.
pub fn evaluate(data: &SequenceData, options: &EvalOptions) -> Metrics {
    // HOTA costs about what the other three cost together (measured on
    // 1000 frames x 50 objects: 16 ms against 12 + 2 + 1), so it runs on a
    // thread of its own; each metric is computed alone, so the numbers are
    // the same either way.
    let (hota, (clear, identity, bcic, bcic_sweep)) = parallel::both(
        || hota::eval_sequence(data),
        || {
            let events = bcic::extract_events(data, &options.bcic);
            let sweep = options
                .bcic_sweep
                .iter()
                .map(|&d| (d, bcic::score_events(data, &events, &options.bcic.with_delta(d))))
                .collect();
            (
                clear::eval_sequence(data),
                identity::eval_sequence(data),
                bcic::score_events(data, &events, &options.bcic),
                sweep,
            )
        },
    );
    Metrics { name: data.name.clone(), hota, clear, identity, bcic, bcic_sweep }
}

/// Reads, prepares and evaluates one raw sequence.
pub fn evaluate_raw(raw: &RawSequence, options: &EvalOptions) -> Result<Metrics> {
    Ok(evaluate(&SequenceData::prepare(raw, options.similarity, options.preproc)?, options))
}

/// Combines sequences as TrackEval does (in the order given; TrackEval's is
/// sorted by name), under `name`.
pub fn combine(name: impl Into<String>, all: &[Metrics]) -> Metrics {
    let hotas: Vec<Hota> = all.iter().map(|m| m.hota.clone()).collect();
    let clears: Vec<Clear> = all.iter().map(|m| m.clear.clone()).collect();
    let ids: Vec<Identity> = all.iter().map(|m| m.identity.clone()).collect();
    let bcics: Vec<Bcic> = all.iter().map(|m| m.bcic.clone()).collect();
    let sweep = match all.first() {
        Some(first) => first
            .bcic_sweep
            .iter()
            .enumerate()
            .map(|(k, &(d, _))| {
                let per_seq: Vec<Bcic> = all.iter().map(|m| m.bcic_sweep[k].1.clone()).collect();
                (d, bcic::combine(&per_seq))
            })
            .collect(),
        None => Vec::new(),
    };
    Metrics {
        name: name.into(),
        hota: hota::combine(&hotas),
        clear: clear::combine(&clears),
        identity: identity::combine(&ids),
        bcic: bcic::combine(&bcics),
        bcic_sweep: sweep,
    }
}

impl Metrics {
    /// The headline numbers, in output order: name, value (ratios in percent,
    /// as TrackEval prints them; `None` for an undefined BCIC), and whether it
    /// is a count.
    pub fn summary(&self) -> Vec<(&'static str, Option<f64>, bool)> {
        let m = self;
        let pct = |v: f64| Some(100.0 * v);
        let hota = |f: &[f64; hota::NUM_ALPHAS]| pct(Hota::mean_of(f));
        let count = |v: u64| Some(v as f64);
        let (h, c, i) = (&m.hota, &m.clear, &m.identity);
        vec![
            ("HOTA", hota(&h.hota), false),
            ("DetA", hota(&h.det_a), false),
            ("AssA", hota(&h.ass_a), false),
            ("LocA", hota(&h.loc_a), false),
            ("DetRe", hota(&h.det_re), false),
            ("DetPr", hota(&h.det_pr), false),
            ("AssRe", hota(&h.ass_re), false),
            ("AssPr", hota(&h.ass_pr), false),
            ("MOTA", pct(c.mota), false),
            ("MOTP", pct(c.motp), false),
            ("IDF1", pct(i.idf1), false),
            ("IDP", pct(i.idp), false),
            ("IDR", pct(i.idr), false),
            ("IDSW", count(c.idsw), true),
            ("MT", count(c.mt), true),
            ("ML", count(c.ml), true),
            ("Frag", count(c.frag), true),
            ("BCIC", m.bcic.value().map(|v| 100.0 * v), false),
        ]
    }

    /// The counts behind the headline numbers.
    pub fn counts(&self) -> [(&'static str, u64); 8] {
        let m = self;
        let (c, i) = (&m.clear, &m.identity);
        [
            ("PT", c.pt),
            ("CLR_TP", c.clr_tp),
            ("CLR_FN", c.clr_fn),
            ("CLR_FP", c.clr_fp),
            ("IDTP", i.idtp),
            ("IDFN", i.idfn),
            ("IDFP", i.idfp),
            ("BCIC_events", m.bcic.num_events() as u64),
        ]
    }
}

fn json_number(v: Option<f64>, is_count: bool) -> String {
    match v {
        None => "null".into(),
        Some(v) if is_count => format!("{}", v as u64),
        Some(v) => serde_json::to_string(&v).expect("finite numbers serialize"),
    }
}

/// What `cylindtrack eval --json` prints: one object per sequence, then
/// `combined`, one member per line; each has the keys of
/// [`Metrics::summary`] then of [`Metrics::counts`], and `BCIC_sweep` when
/// a sweep was asked.
pub fn report_json(sequences: &[Metrics], combined: &Metrics) -> String {
    use std::fmt::Write as _;
    let mut out = String::from("{\n");
    let rows: Vec<&Metrics> = sequences.iter().chain(std::iter::once(combined)).collect();
    for (k, m) in rows.iter().enumerate() {
        let mut fields: Vec<String> = m
            .summary()
            .into_iter()
            .map(|(key, v, is_count)| format!("\"{key}\": {}", json_number(v, is_count)))
            .chain(m.counts().into_iter().map(|(key, v)| format!("\"{key}\": {v}")))
            .collect();
        if !m.bcic_sweep.is_empty() {
            let sweep: Vec<String> = m
                .bcic_sweep
                .iter()
                .map(|(d, b)| format!("\"{d}\": {}", json_number(b.value().map(|v| 100.0 * v), false)))
                .collect();
            fields.push(format!("\"BCIC_sweep\": {{{}}}", sweep.join(", ")));
        }
        let name = serde_json::to_string(&m.name).expect("strings serialize");
        let sep = if k + 1 < rows.len() { "," } else { "" };
        let _ = writeln!(out, "  {name}: {{{}}}{sep}", fields.join(", "));
    }
    out.push_str("}\n");
    out
}
