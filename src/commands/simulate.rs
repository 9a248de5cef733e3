//! `cylindtrack simulate`: a named panoramic scenario as a MOTChallenge
//! tree (`<seq>/seqinfo.ini`, `gt/gt.txt`, `det/det.txt` with depth as an
//! 11th column, `ego.txt`, and with `--render` the frames in `img1/`).
//! The fleet scenarios (warehouse, corridor, load) write one such tree per
//! robot, with `pose.txt` and `time.txt`, and the fleet's ground truth
//! `fleet_gt.txt` (`time,id,x,y,robots`) that `eval --fleet` scores against.

use crate::Result;
use crate::geometry::ErpFrame;
use crate::sim::{self, ScenarioConfig, SimSequence};
use std::path::{Path, PathBuf};

#[derive(clap::Args, Debug, Clone)]
pub struct SimulateArgs {
    /// seam, crowd, turning or mixed; or a multi-robot scene: warehouse,
    /// corridor or load.
    #[arg(long)]
    pub scenario: String,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Frames (default: the scenario's, 450).
    #[arg(long)]
    pub frames: Option<u64>,
    #[arg(long, default_value_t = 2048.0)]
    pub width: f64,
    #[arg(long, default_value_t = 480.0)]
    pub height: f64,
    #[arg(long, default_value_t = 30.0)]
    pub fps: f64,
    /// Detector seam padding (default: the scenario's; false splits a person on the seam in two).
    #[arg(long)]
    pub seam_padding: Option<bool>,
    /// Also write the frames as JPEG under <seq>/img1/.
    #[arg(long)]
    pub render: bool,
    /// With --render: the camera's faults from the degraded-sensor suite,
    /// comma-separated (blur, noise, flicker, jpeg, occlusion, drop), `all`
    /// or `clean`; what was done to each frame goes to <seq>/degradations.txt.
    #[arg(long, default_value = "clean")]
    pub degrade: String,
    /// The seed the faults draw from (default: --seed).
    #[arg(long)]
    pub degrade_seed: Option<u64>,
    /// Length of a multi-robot scene, seconds (default: the scenario's).
    #[arg(long)]
    pub seconds: Option<f64>,
}

impl SimulateArgs {
    pub fn new(scenario: &str, seed: u64) -> Self {
        Self {
            scenario: scenario.to_string(),
            seed,
            frames: None,
            width: 2048.0,
            height: 480.0,
            fps: 30.0,
            seam_padding: None,
            render: false,
            degrade: "clean".into(),
            degrade_seed: None,
            seconds: None,
        }
    }

    pub fn config(&self) -> Result<ScenarioConfig> {
        let mut config = ScenarioConfig::named(&self.scenario)?;
        config.frame = ErpFrame::new(self.width, self.height)?;
        config.fps = self.fps;
        if let Some(n) = self.frames {
            config.frames = n;
        }
        if let Some(padding) = self.seam_padding {
            config.detector.seam_padding = padding;
        }
        Ok(config)
    }

    pub fn sequence(&self) -> Result<SimSequence> {
        Ok(sim::simulate(&self.config()?, self.seed)?)
    }
}

/// Simulates and writes the tree under `out`; returns the sequence folder
/// (a multi-robot scene's folder of robots).
pub fn run(args: &SimulateArgs, out: &Path) -> Result<PathBuf> {
    let faults = sim::degrade::Degradations::parse("--degrade", &args.degrade, args.degrade_seed.unwrap_or(args.seed))?;
    if sim::fleet::FLEET_SCENARIOS.contains(&args.scenario.as_str()) {
        return fleet(args, !faults.is_clean() || args.degrade_seed.is_some(), out);
    }
    if args.seconds.is_some() {
        return Err(crate::Error::invalid("--seconds", "is the length of a multi-robot scene; use --frames"));
    }
    if !faults.is_clean() && !args.render {
        return Err(crate::Error::invalid("--degrade", "acts on rendered frames; add --render"));
    }
    let sequence = args.sequence()?;
    let dir = sequence.write_tree(out)?;
    if args.render {
        let bar = crate::progress::bar("rendering", sequence.frames.len() as u64);
        if faults.is_clean() {
            sim::raster::write_frames_with_progress(&sequence, &dir, |_| bar.inc(1))?;
        } else {
            sim::degrade::write_frames(&sequence, &dir, &faults, |_| bar.inc(1))?;
        }
        bar.finish_and_clear();
    }
    Ok(dir)
}

/// `degraded`: faults (or their seed) were asked for.
fn fleet(args: &SimulateArgs, degraded: bool, out: &Path) -> Result<PathBuf> {
    // The robots' cameras, rates and detector are the scene's own.
    for (flag, given) in [("--frames", args.frames.is_some()), ("--render", args.render), ("--degrade", degraded)] {
        if given {
            return Err(crate::Error::invalid(
                flag,
                format!("does not apply to the multi-robot scene {:?}", args.scenario),
            ));
        }
    }
    let mut scenario = sim::fleet::FleetScenario::named(&args.scenario)?;
    if let Some(s) = args.seconds {
        scenario.seconds = s;
    }
    Ok(sim::fleet::simulate_fleet(&scenario, args.seed)?.write_tree(out)?)
}
