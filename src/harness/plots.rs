//! PNG and SVG figures of evaluations and sweeps, with plotters.
//!
//! Text needs a font: plotters' `ab_glyph` backend renders from font bytes, and the
//! binary carries its own (DejaVu Sans cut to Latin, Greek and a few symbols, 62 KB;
//! `assets/fonts/`, with its licence), so plots are drawn on any machine. `$PFMARL_FONT`
//! names another TrueType file to use instead.

use super::{Condition, EvalReport};
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::Path;
use std::sync::OnceLock;

/// The bundled font: DejaVu Sans (Bitstream Vera licence, `assets/fonts/LICENSE-DejaVu`),
/// subset with fonttools' `pyftsubset` to the characters the labels use.
static BUNDLED_FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans-subset.ttf");

/// Registers the font once: `$PFMARL_FONT` when set, else the bundled one; the error
/// names a `$PFMARL_FONT` that cannot be read or used.
fn ensure_font() -> Result<(), PlotError> {
    static FONT: OnceLock<Result<(), PlotError>> = OnceLock::new();
    FONT.get_or_init(|| {
        let (bytes, source): (&'static [u8], String) = match std::env::var("PFMARL_FONT") {
            Ok(path) => {
                let bytes = std::fs::read(&path).map_err(|e| {
                    PlotError::Font(format!("PFMARL_FONT={path} cannot be read: {e}"))
                })?;
                // plotters keeps fonts for the whole process: leaking the bytes once is the intent.
                (
                    Box::leak(bytes.into_boxed_slice()),
                    format!("PFMARL_FONT={path}"),
                )
            }
            Err(_) => (BUNDLED_FONT, "the bundled font".into()),
        };
        plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
            .map_err(|_| PlotError::Font(format!("{source} is not a usable TrueType font")))
    })
    .clone()
}

/// Why a figure was not written (the results are, whatever happens here).
#[derive(Clone, Debug, thiserror::Error, PartialEq)]
pub enum PlotError {
    /// `$PFMARL_FONT` names a file that cannot be read or is no usable font.
    #[error("{0}")]
    Font(String),
    /// plotters could not draw or write the figure (its message).
    #[error("cannot draw the figure: {0}")]
    Draw(String),
}

fn err(e: impl std::fmt::Display) -> PlotError {
    PlotError::Draw(e.to_string())
}

/// One named, coloured line of points.
type Series<'a> = (&'a str, RGBColor, Vec<(f64, f64)>);

/// One learning curve: its condition (colour), label and (x, y) points.
pub type Curve = (Condition, String, Vec<(f64, f64)>);

/// Colours by condition.
fn colour(c: Condition) -> RGBColor {
    match c {
        Condition::Oracle => RGBColor(40, 110, 180),
        Condition::Noisy => RGBColor(210, 80, 60),
        Condition::Filtered => RGBColor(40, 150, 80),
        Condition::Rounded => RGBColor(150, 110, 40),
    }
}

/// Mean return per condition with its 95% interval (`<dir>/returns.{png,svg}`), and the
/// filtered state-exact rate by step (`<dir>/estimation.{png,svg}`).
pub fn plot_eval(report: &EvalReport, dir: &Path) -> Result<(), PlotError> {
    let conds: Vec<(Condition, f64, [f64; 2])> = Condition::ALL
        .iter()
        .filter_map(|&c| {
            report
                .conditions
                .get(c.name())
                .map(|r| (c, r.mean_return, r.ci95))
        })
        .collect();
    let top = conds.iter().map(|c| c.2[1]).fold(0.0f64, f64::max).max(0.1) * 1.15;
    let title = format!(
        "{}: team return, sigma {}, J = {}",
        report.env, report.noise_sigma, report.particles
    );
    both_returns(&dir.join("returns"), &title, &conds, top)?;
    if let Some(est) = report
        .conditions
        .get("filtered")
        .and_then(|r| r.estimation.as_ref())
    {
        let series: Vec<(f64, f64)> = est
            .state_exact_by_step
            .iter()
            .enumerate()
            .map(|(k, &v)| (k as f64, v))
            .collect();
        let obs = est.observation_exact_rate;
        let title = format!(
            "{}: filtered estimate exact, by step (obs exact {:.0}%)",
            report.env,
            obs * 100.0
        );
        both_lines(
            &dir.join("estimation"),
            &title,
            "step",
            "state exact rate",
            &[(
                "filtered (state exact)",
                colour(Condition::Filtered),
                series,
            )],
            1.0,
        )?;
    }
    Ok(())
}

/// Draws the same chart into `<stem>.png` and `<stem>.svg` (`$draw` is called with each root).
macro_rules! png_and_svg {
    ($stem:expr, $draw:expr) => {{
        ensure_font()?;
        let (png, svg) = ($stem.with_extension("png"), $stem.with_extension("svg"));
        {
            let root = BitMapBackend::new(&png, (800, 500)).into_drawing_area();
            root.fill(&WHITE).map_err(err)?;
            $draw(&root)?;
            root.present().map_err(err)?;
        }
        let root = SVGBackend::new(&svg, (800, 500)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        $draw(&root)?;
        root.present().map_err(err)
    }};
}

/// The returns chart as `<stem>.png` and `<stem>.svg`.
fn both_returns(
    stem: &Path,
    title: &str,
    conds: &[(Condition, f64, [f64; 2])],
    top: f64,
) -> Result<(), PlotError> {
    png_and_svg!(stem, |root| draw_bars(root, title, conds, top))
}

fn draw_bars<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    title: &str,
    conds: &[(Condition, f64, [f64; 2])],
    top: f64,
) -> Result<(), PlotError>
where
    DB::ErrorType: 'static,
{
    let k = conds.len().max(1) as f64;
    let mut chart = ChartBuilder::on(root)
        .caption(title, ("sans-serif", 20))
        .margin(15)
        .x_label_area_size(35)
        .y_label_area_size(55)
        .build_cartesian_2d(-0.5..k - 0.5, 0.0..top)
        .map_err(err)?;
    let names: Vec<&str> = conds.iter().map(|c| c.0.name()).collect();
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(conds.len())
        .x_label_formatter(&|x| {
            let i = x.round();
            if (x - i).abs() < 1e-6 && i >= 0.0 {
                names
                    .get(i as usize)
                    .map_or(String::new(), |s| s.to_string())
            } else {
                String::new()
            }
        })
        .y_desc("mean team return (95% CI)")
        .draw()
        .map_err(err)?;
    for (i, &(c, mean, ci)) in conds.iter().enumerate() {
        let x = i as f64;
        chart
            .draw_series(std::iter::once(Rectangle::new(
                [(x - 0.3, 0.0), (x + 0.3, mean)],
                colour(c).filled(),
            )))
            .map_err(err)?;
        let bar = [(x, ci[0]), (x, ci[1])];
        let cap =
            |y: f64| PathElement::new(vec![(x - 0.1, y), (x + 0.1, y)], BLACK.stroke_width(2));
        chart
            .draw_series([
                PathElement::new(bar.to_vec(), BLACK.stroke_width(2)),
                cap(ci[0]),
                cap(ci[1]),
            ])
            .map_err(err)?;
    }
    Ok(())
}

/// A line chart as `<stem>.png` and `<stem>.svg`.
fn both_lines(
    stem: &Path,
    title: &str,
    x_desc: &str,
    y_desc: &str,
    series: &[Series],
    top: f64,
) -> Result<(), PlotError> {
    png_and_svg!(stem, |root| draw_lines(
        root, title, x_desc, y_desc, series, top
    ))
}

fn draw_lines<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    title: &str,
    x_desc: &str,
    y_desc: &str,
    series: &[Series],
    top: f64,
) -> Result<(), PlotError>
where
    DB::ErrorType: 'static,
{
    let xs = series.iter().flat_map(|s| s.2.iter().map(|p| p.0));
    let (lo, hi) = xs.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
        (a.min(x), b.max(x))
    });
    let (lo, hi) = if lo.is_finite() && hi > lo {
        (lo, hi)
    } else {
        (0.0, 1.0)
    };
    let mut chart = ChartBuilder::on(root)
        .caption(title, ("sans-serif", 20))
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(55)
        .build_cartesian_2d(lo..hi, 0.0..top)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .y_desc(y_desc)
        .draw()
        .map_err(err)?;
    for (name, c, points) in series {
        let c = *c;
        chart
            .draw_series(LineSeries::new(points.iter().copied(), c.stroke_width(2)))
            .map_err(err)?
            .label(*name)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
        chart
            .draw_series(points.iter().map(|&p| Circle::new(p, 3, c.filled())))
            .map_err(err)?;
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(err)?;
    Ok(())
}

/// Return of every condition against the swept value (`<dir>/sweep_return.{png,svg}`), and
/// the filtered and rounded observation-exact rates (`<dir>/sweep_estimation.{png,svg}`).
pub fn plot_sweep(param: &str, runs: &[(f64, EvalReport)], dir: &Path) -> Result<(), PlotError> {
    let Some((_, first)) = runs.first() else {
        return Ok(());
    };
    let mut returns = Vec::new();
    let mut top = 0.1f64;
    for c in Condition::ALL {
        let pts: Vec<(f64, f64)> = runs
            .iter()
            .filter_map(|(v, r)| r.conditions.get(c.name()).map(|x| (*v, x.mean_return)))
            .collect();
        top = pts.iter().map(|p| p.1).fold(top, f64::max);
        if !pts.is_empty() {
            returns.push((c.name(), colour(c), pts));
        }
    }
    both_lines(
        &dir.join("sweep_return"),
        &format!("{}: mean team return against {param}", first.env),
        param,
        "mean team return",
        &returns,
        top * 1.15,
    )?;
    let mut quality = Vec::new();
    for c in [Condition::Filtered, Condition::Rounded] {
        let pts: Vec<(f64, f64)> = runs
            .iter()
            .filter_map(|(v, r)| {
                r.conditions
                    .get(c.name())
                    .and_then(|x| x.estimation.as_ref())
                    .map(|e| (*v, e.observation_exact_rate))
            })
            .collect();
        if !pts.is_empty() {
            quality.push((c.name(), colour(c), pts));
        }
    }
    if !quality.is_empty() {
        both_lines(
            &dir.join("sweep_estimation"),
            &format!("{}: observations exact against {param}", first.env),
            param,
            "obs exact rate",
            &quality,
            1.0,
        )?;
    }
    Ok(())
}

/// Learning curves (mean team return of recent episodes against env steps), one line
/// per condition, as `<stem>.{png,svg}`.
///
/// Each curve is (condition, label, points); a second curve of the same condition (a
/// variant, such as the filtered `mean` input) gets a darker shade of its colour.
pub fn plot_curves(stem: &Path, title: &str, curves: &[Curve]) -> Result<(), PlotError> {
    let series: Vec<Series> = curves
        .iter()
        .enumerate()
        .map(|(k, (c, label, pts))| {
            let earlier = curves[..k].iter().filter(|x| x.0 == *c).count() as u8;
            let RGBColor(r, g, b) = colour(*c);
            let shade = |v: u8| v / (1 + earlier);
            (
                label.as_str(),
                RGBColor(shade(r), shade(g), shade(b)),
                pts.clone(),
            )
        })
        .collect();
    let top = series
        .iter()
        .flat_map(|s| s.2.iter().map(|p| p.1))
        .fold(0.1f64, f64::max);
    both_lines(
        stem,
        title,
        "env steps",
        "mean team return",
        &series,
        top * 1.15,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_font_draws_the_labels_text() {
        ensure_font().unwrap();
        let (w, h) = (240u32, 40u32);
        let mut pixels = vec![255u8; (w * h * 3) as usize];
        {
            let area = BitMapBackend::with_buffer(&mut pixels, (w, h)).into_drawing_area();
            let style = ("sans-serif", 22).into_font().color(&BLACK);
            area.draw_text("sigma 0.5: α β σ ±", &style, (4, 8))
                .unwrap();
            area.present().unwrap();
        }
        // Glyphs darken pixels; a missing font or missing glyphs would leave few.
        let dark = pixels.chunks_exact(3).filter(|p| p[0] < 128).count();
        assert!(dark > 300, "{dark} dark pixels");
    }
}
