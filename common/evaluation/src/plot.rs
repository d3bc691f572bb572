//! PNG line charts (plotters) for training and evaluation curves: output files, like the
//! dataset writers.

use crate::{Context, Error, Result};
use plotters::prelude::*;
use std::path::Path;
use std::sync::OnceLock;

/// The font plots use: `$EXPO_FONT`, else DejaVu Sans (Debian's fonts-dejavu-core, installed by
/// scripts/setup.sh). Registered once per process.
fn init_font() -> Result<()> {
    static FONT: OnceLock<Result<(), String>> = OnceLock::new();
    FONT.get_or_init(|| {
        let path =
            std::env::var("EXPO_FONT").unwrap_or_else(|_| "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf".into());
        let bytes = std::fs::read(&path)
            .map_err(|e| format!("plot font {path}: {e} (install fonts-dejavu-core or set EXPO_FONT)"))?;
        let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
        plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
            .map_err(|_| format!("plot font {path}: not a TrueType/OpenType font"))
    })
    .clone()
    .map_err(Error::Plot)
}

/// A plotters error as this crate's, with what was being drawn.
fn plotting<E: std::fmt::Display>(what: &str) -> impl FnOnce(E) -> Error + '_ {
    move |e| Error::Plot(format!("{what}: {e}"))
}

/// One named curve.
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
}

/// Draws `series` as lines into a 1000x500 PNG at `path`; `log_y` for exposures.
pub fn line_chart(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
    log_y: bool,
) -> Result<()> {
    init_font()?;
    let pts = || {
        series
            .iter()
            .flat_map(|s| s.points.iter())
            .filter(|p| p.0.is_finite() && p.1.is_finite() && (!log_y || p.1 > 0.0))
    };
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in pts() {
        (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
    }
    if x0 > x1 {
        (x0, x1, y0, y1) = (0.0, 1.0, 1.0, 2.0);
    }
    if x1 - x0 < 1e-12 {
        x1 = x0 + 1.0;
    }
    if log_y {
        (y0, y1) = (y0 / 1.3, y1 * 1.3);
    } else {
        let pad = ((y1 - y0) * 0.05).max(1e-6);
        (y0, y1) = (y0 - pad, y1 + pad);
    }
    let root = BitMapBackend::new(path, (1000, 500)).into_drawing_area();
    root.fill(&WHITE).map_err(plotting("plot background"))?;
    // The two axis kinds are different types; one macro body serves both.
    macro_rules! finish {
        ($chart:expr) => {{
            let mut chart = $chart.map_err(plotting("plot axes"))?;
            chart.configure_mesh().x_desc(x_label).y_desc(y_label).draw().map_err(plotting("plot mesh"))?;
            for (i, s) in series.iter().enumerate() {
                let color = Palette99::pick(i).to_rgba();
                chart
                    .draw_series(LineSeries::new(
                        s.points.iter().copied().filter(|p| !log_y || p.1 > 0.0),
                        color.stroke_width(2),
                    ))
                    .map_err(plotting("plot series"))?
                    .label(s.name.clone())
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
            }
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .draw()
                .map_err(plotting("plot legend"))?;
        }};
    }
    let mut builder = ChartBuilder::on(&root);
    builder.caption(title, ("sans-serif", 22)).margin(12).x_label_area_size(40).y_label_area_size(70);
    if log_y {
        finish!(builder.build_cartesian_2d(x0..x1, (y0..y1).log_scale()));
    } else {
        finish!(builder.build_cartesian_2d(x0..x1, y0..y1));
    }
    root.present().map_err(plotting(&format!("writing {}", path.display())))?;
    Ok(())
}

/// Writes rows (`#[derive(Serialize)]` structs; their field names are the header) as a CSV file.
pub fn write_csv<T: serde::Serialize>(path: &Path, rows: impl Iterator<Item = T>) -> Result<()> {
    let mut w = csv::Writer::from_path(path).with_context(|| format!("creating {}", path.display()))?;
    for r in rows {
        w.serialize(r).with_context(|| format!("writing {}", path.display()))?;
    }
    w.flush().with_context(|| format!("writing {}", path.display()))
}

/// The rows of a CSV file with a header, by column name; a missing file is no rows, a bad row
/// an error naming the file and line.
pub fn read_csv<T: serde::de::DeserializeOwned>(path: &Path) -> Result<Vec<T>> {
    if !path.exists() {
        return Ok(Vec::new());
    }
    let mut r = csv::Reader::from_path(path).with_context(|| format!("opening {}", path.display()))?;
    r.deserialize()
        .map(|row| {
            row.map_err(|e| {
                let line = e.position().map_or(0, |p| p.line());
                Error::Invalid(format!("{}:{line}: {e}", path.display()))
            })
        })
        .collect()
}

/// Draws training.png from a learner's returns.csv and losses.csv in `out`.
pub fn training_curves(out: &Path) -> Result<()> {
    /// The columns of the learner's returns.csv the chart uses.
    #[derive(serde::Deserialize)]
    struct Ret {
        updates: f64,
        length: f64,
        #[serde(rename = "return")]
        ret: f64,
    }
    let returns: Vec<Ret> = read_csv(&out.join("returns.csv"))?;
    let losses: Vec<agent::sac::LossRow> = read_csv(&out.join("losses.csv"))?;
    let per_step = Series {
        name: "episode return per step".into(),
        points: returns.iter().map(|r| (r.updates, r.ret / r.length.max(1.0))).collect(),
    };
    let entropy = Series {
        name: "policy entropy / 10".into(),
        points: losses.iter().map(|r| (r.update as f64, r.entropy / 10.0)).collect(),
    };
    line_chart(
        &out.join("training.png"),
        "distributed training",
        "updates",
        "per-step return",
        &[per_step, entropy],
        false,
    )
}
