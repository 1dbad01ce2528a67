//! Plots of closed-loop runs in the layout of the paper's Figs. 5–9: for
//! each variant a column of three panels, positions (q_s, q_x), torque (τ
//! with the bounds of 𝓕) and force (f with −f_d), the periods of the
//! scenario's events shaded. SVG or PNG, chosen by the file's extension.

use crate::daemon::Record;
use crate::sim::{Sample, Scenario};
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::{Path, PathBuf};

/// Why a plot could not be drawn.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// Neither `.svg` nor `.png`.
    #[error("{}: the plot must end in .svg or .png", .0.display())]
    Format(PathBuf),
    /// The backend failed (a font, the file).
    #[error("cannot draw {}: {message}", path.display())]
    Draw {
        /// The plot file.
        path: PathBuf,
        /// The backend's report.
        message: String,
    },
}

/// What a plot shows of one step: time [s], q_s and q_x [rad], τ, f and
/// f_d [Nm]; from a simulated [`Sample`] or a daemon's [`Record`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Row {
    /// t [s].
    pub t: f64,
    /// q_s [rad].
    pub q_s: f64,
    /// q_x [rad].
    pub q_x: f64,
    /// τ [Nm].
    pub tau: f64,
    /// f [Nm].
    pub f: f64,
    /// f_d [Nm].
    pub f_d: f64,
}

impl From<&Sample> for Row {
    fn from(s: &Sample) -> Row {
        Row {
            t: s.t,
            q_s: s.measured.q_s,
            q_x: s.q_x,
            tau: s.tau,
            f: s.measured.f,
            f_d: s.measured.f_d,
        }
    }
}

impl Row {
    /// A daemon record at period `period_s` [s].
    pub fn of_record(r: &Record, period_s: f64) -> Row {
        Row {
            t: r.cycle as f64 * period_s,
            q_s: r.q_s,
            q_x: r.q_x,
            tau: r.tau,
            f: r.f,
            f_d: r.f_d,
        }
    }
}

/// The columns every run's CSV starts with, `tbac sim`'s and the daemon's
/// telemetry alike, so that one reader plots both.
pub const LEADING_COLUMNS: [&str; 6] = ["t", "qs", "qx", "tau", "f", "fd"];

/// Reads the rows of a CSV whose leading columns are [`LEADING_COLUMNS`]
/// (`tbac sim`'s and the daemon's telemetry); other columns are ignored.
pub fn read_rows(input: impl std::io::Read) -> Result<Vec<Row>, String> {
    let mut r = csv::Reader::from_reader(input);
    let header = r.headers().map_err(|e| e.to_string())?.clone();
    if header.iter().take(6).ne(LEADING_COLUMNS) {
        return Err(format!(
            "line 1: expected the columns to start t,qs,qx,tau,f,fd, found {}",
            header.iter().collect::<Vec<_>>().join(",")
        ));
    }
    r.records()
        .map(|rec| {
            let rec = rec.map_err(|e| e.to_string())?;
            let line = rec.position().map_or(0, csv::Position::line);
            let mut v = [0.0; 6];
            for (slot, text) in v.iter_mut().zip(rec.iter()) {
                *slot = text
                    .parse()
                    .map_err(|_| format!("line {line}: {text:?} is not a number"))?;
            }
            let [t, q_s, q_x, tau, f, f_d] = v;
            Ok(Row {
                t,
                q_s,
                q_x,
                tau,
                f,
                f_d,
            })
        })
        .collect()
}

/// A labelled line-up of rows: one column of the plot.
pub type Series = (String, Vec<Row>);

/// Points per line at most; longer runs are reduced to the min and max of
/// each bucket, so spikes (contact bounces) survive.
const MAX_POINTS: usize = 1500;

/// Colours of the shaded periods, as the paper labels them: A on the
/// sensor, B on the link, C link held, and the force command.
const SHADES: [(RGBColor, &str); 4] = [
    (RGBColor(80, 140, 255), "sensor force (A)"),
    (RGBColor(255, 90, 90), "link force (B)"),
    (RGBColor(255, 170, 0), "link held (C)"),
    (RGBColor(60, 180, 90), "force command"),
];

/// The file formats a plot can be written in.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    /// Scalable vector graphics.
    Svg,
    /// A bitmap.
    Png,
}

impl Format {
    /// The format `path`'s extension names; checked before any work is
    /// done, so a typo fails at once.
    pub fn of(path: &Path) -> Result<Format, PlotError> {
        match path.extension().and_then(|e| e.to_str()) {
            Some(e) if e.eq_ignore_ascii_case("svg") => Ok(Format::Svg),
            Some(e) if e.eq_ignore_ascii_case("png") => Ok(Format::Png),
            _ => Err(PlotError::Format(path.to_owned())),
        }
    }
}

/// Draws `runs` side by side into `path`; `torque_bounds` is 𝓕 [Nm].
pub fn plot(
    path: &Path,
    runs: &[Series],
    scenario: &Scenario,
    torque_bounds: (f64, f64),
) -> Result<(), PlotError> {
    let columns = u32::try_from(runs.len().max(1)).unwrap_or(1);
    let size = (520 * columns, 780);
    let fail = |e: String| PlotError::Draw {
        path: path.to_owned(),
        message: e,
    };
    match path.extension().and_then(|e| e.to_str()) {
        Some("svg") => draw(
            SVGBackend::new(path, size).into_drawing_area(),
            runs,
            scenario,
            torque_bounds,
        )
        .map_err(fail),
        Some("png") => draw(
            BitMapBackend::new(path, size).into_drawing_area(),
            runs,
            scenario,
            torque_bounds,
        )
        .map_err(fail),
        _ => Err(PlotError::Format(path.to_owned())),
    }
}

fn draw<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    runs: &[Series],
    scenario: &Scenario,
    bounds: (f64, f64),
) -> Result<(), String> {
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    root.fill(&WHITE).map_err(e)?;
    let columns = root.split_evenly((1, runs.len().max(1)));
    for (area, (label, run)) in columns.iter().zip(runs) {
        let area = area.titled(label, ("sans-serif", 22)).map_err(e)?;
        let panels = area.split_evenly((3, 1));
        let t_end = run.last().map_or(1.0, |s| s.t);
        let position: [Line<'_>; 2] = [
            ("q_s", BLUE, &|r: &Row| r.q_s),
            ("q_x", RED, &|r: &Row| r.q_x),
        ];
        panel(
            &panels[0],
            "position [rad]",
            t_end,
            run,
            scenario,
            &position,
            None,
        )
        .map_err(e)?;
        let torque: [Line<'_>; 1] = [("tau", BLACK, &|r: &Row| r.tau)];
        panel(
            &panels[1],
            "torque [Nm]",
            t_end,
            run,
            scenario,
            &torque,
            Some(bounds),
        )
        .map_err(e)?;
        let force: [Line<'_>; 2] = [
            ("f", BLUE, &|r: &Row| r.f),
            ("-f_d", RED, &|r: &Row| -r.f_d),
        ];
        panel(&panels[2], "force [Nm]", t_end, run, scenario, &force, None).map_err(e)?;
    }
    root.present().map_err(e)
}

/// A line of a panel: its legend, colour and value.
type Line<'a> = (&'a str, RGBColor, &'a dyn Fn(&Row) -> f64);

/// One panel: the lines, the event shading and, for torque, the bounds.
fn panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    y_label: &str,
    t_end: f64,
    run: &[Row],
    scenario: &Scenario,
    lines: &[Line<'_>],
    bounds: Option<(f64, f64)>,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let values = run
        .iter()
        .flat_map(|s| lines.iter().map(move |(_, _, f)| f(s)))
        .chain(bounds.into_iter().flat_map(|(lo, hi)| [lo, hi]));
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
        (lo.min(v), hi.max(v))
    });
    let pad = ((hi - lo) * 0.08).max(1e-3);
    let (y0, y1) = if lo.is_finite() {
        (lo - pad, hi + pad)
    } else {
        (-1.0, 1.0)
    };
    let mut chart = ChartBuilder::on(area)
        .margin(6)
        .x_label_area_size(28)
        .y_label_area_size(58)
        .build_cartesian_2d(0.0..t_end, y0..y1)?;
    chart
        .configure_mesh()
        .x_desc("t [s]")
        .y_desc(y_label)
        .light_line_style(WHITE.mix(0.0))
        .draw()?;

    let sc = scenario.get();
    let periods = [
        sc.sensor_force
            .iter()
            .map(|e| (e.start_s, e.end_s))
            .collect::<Vec<_>>(),
        sc.link_force.iter().map(|e| (e.start_s, e.end_s)).collect(),
        sc.link_hold.iter().map(|h| (h.start_s, h.end_s)).collect(),
        sc.force_command
            .iter()
            .map(|e| (e.start_s, e.end_s))
            .collect(),
    ];
    for ((color, _), spans) in SHADES.iter().zip(&periods) {
        chart.draw_series(spans.iter().map(|&(a, b)| {
            Rectangle::new([(a, y0), (b.min(t_end), y1)], color.mix(0.12).filled())
        }))?;
    }
    if let Some((lo, hi)) = bounds {
        for b in [lo, hi] {
            chart.draw_series(LineSeries::new(
                [(0.0, b), (t_end, b)],
                GREEN.mix(0.8).stroke_width(1),
            ))?;
        }
    }
    for &(label, color, value) in lines {
        chart
            .draw_series(LineSeries::new(decimate(run, value), color.stroke_width(1)))?
            .label(label)
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 16, y)], color));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
}

/// (t, value) for a line, reduced to the min and max of each bucket when
/// the run is longer than [`MAX_POINTS`].
fn decimate(run: &[Row], value: &dyn Fn(&Row) -> f64) -> Vec<(f64, f64)> {
    let bucket = run.len().div_ceil(MAX_POINTS).max(1);
    if bucket == 1 {
        return run.iter().map(|s| (s.t, value(s))).collect();
    }
    run.chunks(bucket)
        .flat_map(|chunk| {
            let at = |s: &Row| (s.t, value(s));
            let lo = chunk
                .iter()
                .map(at)
                .fold((0.0, f64::INFINITY), |a, b| if b.1 < a.1 { b } else { a });
            let hi =
                chunk.iter().map(at).fold(
                    (0.0, f64::NEG_INFINITY),
                    |a, b| if b.1 > a.1 { b } else { a },
                );
            if lo.0 <= hi.0 { [lo, hi] } else { [hi, lo] }
        })
        .collect()
}
