//! `expo sim render`: a sequence as the simulator would show it at one exposure.

use anyhow::Context;
use clap::{Args, Subcommand};
use imaging::dataset::Sequence;
use imaging::image::contact_sheet;
use imaging::synth::{choose_seed, synthesize};
use imaging::Exposure;
use rayon::prelude::*;
use std::path::PathBuf;

#[derive(Subcommand, Debug)]
pub enum SimCmd {
    /// Render every bracket at one exposure: 16-bit PNGs plus an 8-bit contact sheet.
    Render(RenderArgs),
}

#[derive(Args, Debug)]
pub struct RenderArgs {
    #[arg(long)]
    pub seq: PathBuf,
    /// Target exposure, µs at 0 dB.
    #[arg(long)]
    pub exposure_us: f64,
    #[arg(long)]
    pub out: PathBuf,
    /// Working size the seeds are resized to first, WIDTHxHEIGHT.
    #[arg(long, default_value = "256x192", value_parser = evaluation::ui::parse_size)]
    pub size: (usize, usize),
    /// Response file; default: the sequence's own pcalib.txt or crf.yaml.
    #[arg(long)]
    pub crf: Option<String>,
}

pub fn run(cmd: SimCmd) -> anyhow::Result<()> {
    match cmd {
        SimCmd::Render(a) => {
            let sheet = render(&a)?;
            println!("rendered into {}; contact sheet {}", a.out.display(), sheet.display());
            Ok(())
        }
    }
}

/// Renders all brackets; returns the contact sheet's path.
pub fn render(a: &RenderArgs) -> anyhow::Result<PathBuf> {
    if !(a.exposure_us.is_finite() && a.exposure_us > 0.0) {
        anyhow::bail!("--exposure-us {} must be a positive number of µs", a.exposure_us);
    }
    let seq = Sequence::open(&a.seq)?;
    let (resp, _) = scenes::resolve_response(&a.seq, a.crf.as_deref())?;
    let lut = resp.lut();
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let target = Exposure(a.exposure_us);
    let pb = evaluation::ui::progress(seq.len(), "rendering");
    let frames: Vec<anyhow::Result<imaging::Image<u8>>> = (0..seq.len())
        .into_par_iter()
        .map(|b| {
            let br = seq.load_bracket(b, Some(a.size))?;
            let k = choose_seed(&br.exposures, target);
            let img = synthesize(&lut, &br.images[k], br.exposures[k], target);
            imaging::imageio::write(&a.out.join(format!("{b:08}.png")), &img)?;
            pb.inc(1);
            Ok(img.to_u8())
        })
        .collect();
    pb.finish_and_clear();
    let frames: Vec<_> = frames.into_iter().collect::<anyhow::Result<_>>()?;
    let picks: Vec<_> =
        if frames.len() <= 48 { frames } else { (0..48).map(|i| frames[i * frames.len() / 48].clone()).collect() };
    let sheet = contact_sheet(&picks, 8, (a.size.0 / 2, a.size.1 / 2), 4)?;
    let path = a.out.join("contact_sheet.png");
    imaging::imageio::write(&path, &sheet)?;
    Ok(path)
}
