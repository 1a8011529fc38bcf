//! The evaluation figures as PNG: ROC curves of every measure on one chart (the paper's Fig. 3)
//! and accepted correct detections against accepted open-set errors as the threshold varies
//! (Fig. 4). Text is drawn with a TrueType font found at run time (DejaVu Sans, or `GMMDET_FONT`).
//! Each figure is drawn into a temporary file beside it and renamed into place ([`gmmdet_core::output`]).

use std::path::{Path, PathBuf};

use plotters::prelude::*;

use super::report::MeasureReport;
use gmmdet_core::output::{OutputError, OutputFile};

#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error(
        "no font for the figures' text: set GMMDET_FONT to a .ttf file (looked for DejaVu Sans)"
    )]
    NoFont,
    #[error("drawing {file}: {message}")]
    Draw { file: String, message: String },
    #[error("creating the figure directory {}: {source}", dir.display())]
    Dir {
        dir: PathBuf,
        source: std::io::Error,
    },
    #[error(transparent)]
    Output(#[from] OutputError),
}

/// The two figure files of a directory, checked as outputs.
#[derive(Debug, Clone)]
pub struct Figures {
    roc: OutputFile,
    accepted: OutputFile,
}

impl Figures {
    /// Creates `dir` if needed and checks `roc.png` and `accepted.png` in it as outputs of a
    /// command reading `inputs`, before any work.
    pub fn prepare(dir: &Path, inputs: &[&Path]) -> Result<Self, PlotError> {
        std::fs::create_dir_all(dir).map_err(|source| PlotError::Dir {
            dir: dir.to_owned(),
            source,
        })?;
        Ok(Self {
            roc: OutputFile::check(&dir.join("roc.png"), inputs)?,
            accepted: OutputFile::check(&dir.join("accepted.png"), inputs)?,
        })
    }

    pub fn roc(&self) -> &Path {
        self.roc.path()
    }

    pub fn accepted(&self) -> &Path {
        self.accepted.path()
    }
}

const FONTS: [&str; 3] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
];

fn register_font() -> Result<(), PlotError> {
    static DONE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let ok = *DONE.get_or_init(|| {
        let from_env = std::env::var("GMMDET_FONT").ok();
        let bytes = from_env
            .iter()
            .map(String::as_str)
            .chain(FONTS)
            .find_map(|p| std::fs::read(p).ok());
        match bytes {
            Some(b) => plotters::style::register_font(
                "sans-serif",
                FontStyle::Normal,
                Box::leak(b.into_boxed_slice()),
            )
            .is_ok(),
            None => false,
        }
    });
    if ok {
        Ok(())
    } else {
        Err(PlotError::NoFont)
    }
}

type Series<'a> = (&'a str, &'a MeasureReport);

/// A chart's title, axis labels and ranges (from 0).
struct Axes<'a> {
    title: &'a str,
    x: &'a str,
    y: &'a str,
    x_max: f64,
    y_max: f64,
}

/// Draws one figure into a temporary file, then renames it over `out`.
fn draw(
    out: &OutputFile,
    ax: &Axes,
    series: &[Series],
    point: impl Fn(&MeasureReport, usize) -> (f64, f64),
) -> Result<(), PlotError> {
    register_font()?;
    let pending = out.begin()?;
    draw_into(pending.temp_path(), out.path(), ax, series, point)?;
    Ok(pending.commit()?)
}

/// Draws into `file`; `shown` names the figure in errors. The backend is dropped on return, before
/// the caller removes or renames `file` (a backend dropped unsaved writes the file again).
fn draw_into(
    file: &Path,
    shown: &Path,
    ax: &Axes,
    series: &[Series],
    point: impl Fn(&MeasureReport, usize) -> (f64, f64),
) -> Result<(), PlotError> {
    let err = |e: &dyn std::fmt::Display| PlotError::Draw {
        file: shown.display().to_string(),
        message: e.to_string(),
    };
    let root = BitMapBackend::new(file, (900, 700)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(ax.title, ("sans-serif", 26))
        .margin(15)
        .x_label_area_size(50)
        .y_label_area_size(70)
        .build_cartesian_2d(0f64..ax.x_max, 0f64..ax.y_max)
        .map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .x_desc(ax.x)
        .y_desc(ax.y)
        .label_style(("sans-serif", 16))
        .draw()
        .map_err(|e| err(&e))?;
    for (i, (name, r)) in series.iter().enumerate() {
        let color = Palette99::pick(i).to_rgba();
        let pts: Vec<(f64, f64)> = (0..r.roc.fpr.len()).map(|j| point(r, j)).collect();
        chart
            .draw_series(LineSeries::new(pts, color.stroke_width(3)))
            .map_err(|e| err(&e))?
            .label(format!("{name} (AUROC {:.3})", r.auroc))
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 24, y)], color.stroke_width(3))
            });
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .background_style(WHITE.mix(0.9))
        .border_style(BLACK)
        .label_font(("sans-serif", 18))
        .draw()
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))
}

/// Writes the ROC and accepted-detections figures.
pub fn write_figures(files: &Figures, series: &[Series]) -> Result<(), PlotError> {
    let roc = Axes {
        title: "ROC: correct (type 0) vs open-set errors (type 2)",
        x: "open-set error rate (FPR)",
        y: "true positive rate",
        x_max: 1.0,
        y_max: 1.0,
    };
    draw(&files.roc, &roc, series, |r, j| {
        (r.roc.fpr[j], r.roc.tpr[j])
    })?;
    let n_neg = series.iter().map(|s| s.1.negatives).max().unwrap_or(1) as f64;
    let n_pos = series.iter().map(|s| s.1.positives).max().unwrap_or(1) as f64;
    let accepted = Axes {
        title: "Accepted detections as the threshold varies",
        x: "accepted open-set errors",
        y: "accepted correct detections",
        x_max: n_neg,
        y_max: n_pos,
    };
    draw(&files.accepted, &accepted, series, |r, j| {
        (
            r.roc.fpr[j] * r.negatives as f64,
            r.roc.tpr[j] * r.positives as f64,
        )
    })
}
