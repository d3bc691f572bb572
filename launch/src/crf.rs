//! `expo crf calibrate | validate`.

use anyhow::Context;
use clap::{Args, Subcommand};
use imaging::dataset::Sequence;
use scenes::calibrate::{calibrate, CalibrateConfig};
use scenes::validate::{validate, ValidateConfig, Validation};
use std::path::PathBuf;

#[derive(Subcommand, Debug)]
pub enum CrfCmd {
    /// Fit a response to a sequence's brackets (Debevec-Malik) and write it as a g_func YAML.
    Calibrate(CalibrateArgs),
    /// Predict each bracket frame from the next-shorter one and report the 8-bit error.
    Validate(ValidateArgs),
}

#[derive(Args, Debug)]
pub struct CalibrateArgs {
    #[arg(long)]
    pub seq: PathBuf,
    #[arg(long)]
    pub out: PathBuf,
    /// Smoothness weight (relative to the data term).
    #[arg(long, default_value_t = CalibrateConfig::default().lambda)]
    pub lambda: f64,
    /// Pixel samples per bracket.
    #[arg(long, default_value_t = CalibrateConfig::default().samples_per_bracket)]
    pub samples: usize,
}

#[derive(Args, Debug)]
pub struct ValidateArgs {
    #[arg(long)]
    pub seq: PathBuf,
    /// A g_func YAML or pcalib file, or `linear` for plain linear scaling; default: the
    /// sequence's own pcalib.txt or crf.yaml.
    #[arg(long)]
    pub crf: Option<String>,
    /// Print one JSON object (with `pairs`, `mae8`, `pixels`, `per_pair`).
    #[arg(long)]
    pub json: bool,
}

pub fn run(cmd: CrfCmd) -> anyhow::Result<()> {
    match cmd {
        CrfCmd::Calibrate(a) => {
            let cal = calibrate_cmd(&a)?;
            println!(
                "{}: response from {} samples ({} observations){}",
                a.out.display(),
                cal.samples,
                cal.observations,
                if cal.monotone_fixes > 0 {
                    format!(", {} level(s) raised to keep it increasing", cal.monotone_fixes)
                } else {
                    String::new()
                }
            );
            Ok(())
        }
        CrfCmd::Validate(a) => {
            let (v, source) = validate_cmd(&a)?;
            if a.json {
                let mut obj = serde_json::to_value(&v)?;
                obj["crf"] = serde_json::Value::String(source);
                println!("{}", serde_json::to_string(&obj)?);
            } else {
                println!(
                    "{} with {}: {} pairs, {} pixels, mae8 {:.3}",
                    a.seq.display(),
                    source,
                    v.pairs,
                    v.pixels,
                    v.mae8
                );
            }
            Ok(())
        }
    }
}

pub fn calibrate_cmd(a: &CalibrateArgs) -> anyhow::Result<scenes::calibrate::Calibration> {
    let seq = Sequence::open(&a.seq)?;
    let cfg = CalibrateConfig { lambda: a.lambda, samples_per_bracket: a.samples, ..Default::default() };
    let cal = calibrate(&seq, &cfg).with_context(|| format!("calibrating from {}", a.seq.display()))?;
    if let Some(parent) = a.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    }
    std::fs::write(&a.out, cal.response.to_g_func_yaml()).with_context(|| format!("writing {}", a.out.display()))?;
    Ok(cal)
}

pub fn validate_cmd(a: &ValidateArgs) -> anyhow::Result<(Validation, String)> {
    let seq = Sequence::open(&a.seq)?;
    let (resp, source) = scenes::resolve_response(&a.seq, a.crf.as_deref())?;
    let v = validate(&seq, &resp, &ValidateConfig::default())
        .with_context(|| format!("validating on {}", a.seq.display()))?;
    Ok((v, source))
}
