//! Plots of closed-loop runs in the layout of the paper's Figs. 5–9: for
//! each run (a variant, a file, a joint of the arm) a column of three
//! panels, positions (q_s, q_x), torque (τ with the bounds of 𝓕) and force
//! (f with −f_d), the periods of the scenario's events shaded. Columns wrap
//! into a grid of at most [`GRID_COLUMNS`] a row; each panel's legend
//! stands beside it, outside the data, and one band under the grid names
//! the shaded events. The same quantity has the same y-range in every
//! column unless asked otherwise ([`Scales`]), so columns compare at a
//! glance. SVG or PNG, chosen by the file's extension.
//!
//! Also the one reader of run CSVs ([`read_joints`]): `tbac sim`'s and the
//! daemon's telemetry, the latter split by its `joint` column.

use crate::daemon::Record;
use crate::sim::scenario::RawForce;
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

/// The column that names a row's joint in the daemon's telemetry.
pub const JOINT_COLUMN: &str = "joint";

/// Why a run CSV could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    /// Not CSV, or a row of the wrong length; the reader names the line.
    #[error(transparent)]
    Csv(#[from] csv::Error),
    /// The header does not start with [`LEADING_COLUMNS`].
    #[error("line 1: expected the columns to start t,qs,qx,tau,f,fd, found {found}")]
    Header {
        /// The header as found.
        found: String,
    },
    /// A cell of the leading columns is not a number.
    #[error("line {line}: {column} = {text:?} is not a number")]
    Number {
        /// The line, counted from 1 (the header).
        line: u64,
        /// The column's name.
        column: &'static str,
        /// The cell.
        text: String,
    },
}

/// The rows of one joint in a run CSV.
#[derive(Clone, Debug, PartialEq)]
pub struct JointRows {
    /// The joint's name from the `joint` column; `None` for a CSV without
    /// one (`tbac sim`'s: a single joint).
    pub joint: Option<String>,
    /// Its rows, in the file's order.
    pub rows: Vec<Row>,
}

/// Reads a CSV whose leading columns are [`LEADING_COLUMNS`] (`tbac sim`'s
/// and the daemon's telemetry) into one [`JointRows`] per joint: split by
/// the [`JOINT_COLUMN`] where the header has one, the joints in the order
/// they first appear; else all rows as one. Other columns are ignored.
pub fn read_joints(input: impl std::io::Read) -> Result<Vec<JointRows>, ReadError> {
    let mut r = csv::Reader::from_reader(input);
    let header = r.headers()?.clone();
    if header
        .iter()
        .take(LEADING_COLUMNS.len())
        .ne(LEADING_COLUMNS)
    {
        return Err(ReadError::Header {
            found: header.iter().collect::<Vec<_>>().join(","),
        });
    }
    let joint_at = header.iter().position(|h| h == JOINT_COLUMN);
    // The daemon's telemetry: its stop's record (zero torque once the run
    // is over) is not drawn, as it is no torque drop of the run.
    let stopped = (crate::wire::DaemonState::Stopped as u8).to_string();
    let state_at = header.iter().position(|h| h == "state");
    let mut joints: Vec<JointRows> = Vec::new();
    if joint_at.is_none() {
        joints.push(JointRows {
            joint: None,
            rows: Vec::new(),
        });
    }
    for rec in r.records() {
        let rec = rec?;
        if state_at.and_then(|k| rec.get(k)) == Some(stopped.as_str()) {
            continue;
        }
        let line = rec.position().map_or(0, csv::Position::line);
        let mut v = [0.0; 6];
        for ((slot, text), column) in v.iter_mut().zip(rec.iter()).zip(LEADING_COLUMNS) {
            *slot = text.parse().map_err(|_| ReadError::Number {
                line,
                column,
                text: text.to_owned(),
            })?;
        }
        let [t, q_s, q_x, tau, f, f_d] = v;
        let row = Row {
            t,
            q_s,
            q_x,
            tau,
            f,
            f_d,
        };
        let name = joint_at.and_then(|k| rec.get(k));
        let k = match joints.iter().position(|j| j.joint.as_deref() == name) {
            Some(k) => k,
            None => {
                joints.push(JointRows {
                    joint: name.map(str::to_owned),
                    rows: Vec::new(),
                });
                joints.len() - 1
            }
        };
        joints[k].rows.push(row);
    }
    Ok(joints)
}

/// One column of a plot: a run, its label, its controller's 𝓕 and the
/// scenario it ran (for the shading).
#[derive(Clone, Debug)]
pub struct Column<'a> {
    /// The title over the column, e.g. `cPABC` or `telemetry · elbow`.
    pub label: String,
    /// The run.
    pub rows: Vec<Row>,
    /// 𝓕 = [torque_min, torque_max] [Nm] of the run's controller.
    pub bounds: (f64, f64),
    /// The scenario, for the shaded event periods.
    pub scenario: &'a Scenario,
}

/// Whether the columns share their axes' ranges.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Scales {
    /// The same quantity (position, torque, force) has the same y-range in
    /// every column, their union, and the time axes are equal: columns
    /// compare at a glance.
    #[default]
    Shared,
    /// Each column's axes fit its own run.
    Own,
}

/// Points per line at most; longer runs are reduced to the min and max of
/// each bucket, so spikes (contact bounces) survive.
const MAX_POINTS: usize = 1500;

/// At most this many columns in a row of the grid; more wrap.
pub const GRID_COLUMNS: usize = 3;

/// A column's size [px]: its three panels and their legends.
const CELL: (u32, u32) = (600, 760);

/// Width of the legend beside each panel [px].
const LEGEND_WIDTH: u32 = 104;

/// Height of the band under the grid that names the shaded events [px].
const BAND_HEIGHT: u32 = 40;

const FONT: &str = "sans-serif";

/// A kind of event a scenario shades: its colour, its name in the
/// legend and its periods [s].
struct Shade {
    color: RGBColor,
    name: &'static str,
    periods: fn(&Scenario) -> Vec<(f64, f64)>,
}

/// The kinds of event, in the paper's words: A on the sensor, B on the
/// link, C link held, and the force command.
const SHADES: [Shade; 4] = [
    Shade {
        color: RGBColor(80, 140, 255),
        name: "sensor force (A)",
        periods: |s| spans(&s.get().sensor_force),
    },
    Shade {
        color: RGBColor(255, 90, 90),
        name: "link force (B)",
        periods: |s| spans(&s.get().link_force),
    },
    Shade {
        color: RGBColor(255, 170, 0),
        name: "link held (C)",
        periods: |s| {
            s.get()
                .link_hold
                .iter()
                .map(|h| (h.start_s, h.end_s))
                .collect()
        },
    },
    Shade {
        color: RGBColor(60, 180, 90),
        name: "force command",
        periods: |s| spans(&s.get().force_command),
    },
];

/// The periods of force events [s].
fn spans(events: &[RawForce]) -> Vec<(f64, f64)> {
    events.iter().map(|e| (e.start_s, e.end_s)).collect()
}

/// How a period is shaded: light enough that the lines stay readable.
const SHADE_ALPHA: f64 = 0.14;

/// The colour of the 𝓕 bound lines.
const BOUNDS_COLOR: RGBColor = RGBColor(0, 150, 0);

/// A line of a panel: its legend, colour, width and value.
struct Line {
    label: &'static str,
    color: RGBColor,
    /// [px]: q_s is drawn wider, so that q_x on it leaves it visible.
    width: u32,
    value: fn(&Row) -> f64,
}

/// A panel: its axis, lines and whether it shows 𝓕.
struct Panel {
    y_label: &'static str,
    lines: &'static [Line],
    bounds: bool,
}

/// The three panels of a column, top to bottom, as in the paper.
const PANELS: [Panel; 3] = [
    Panel {
        y_label: "position [rad]",
        lines: &[
            Line {
                label: "q_s",
                color: BLUE,
                width: 2,
                value: |r| r.q_s,
            },
            Line {
                label: "q_x",
                width: 1,
                color: RED,
                value: |r| r.q_x,
            },
        ],
        bounds: false,
    },
    Panel {
        y_label: "torque [Nm]",
        lines: &[Line {
            label: "τ",
            color: BLACK,
            width: 1,
            value: |r| r.tau,
        }],
        bounds: true,
    },
    Panel {
        y_label: "force [Nm]",
        lines: &[
            Line {
                label: "f",
                width: 1,
                color: BLUE,
                value: |r| r.f,
            },
            Line {
                label: "−f_d",
                width: 1,
                color: RED,
                value: |r| -r.f_d,
            },
        ],
        bounds: false,
    },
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

/// Draws `columns` into `path`, in a grid of at most [`GRID_COLUMNS`] a
/// row, their axes as `scales` says.
pub fn plot(path: &Path, columns: &[Column<'_>], scales: Scales) -> Result<(), PlotError> {
    let format = Format::of(path)?;
    let n = columns.len().max(1);
    let across = n.min(GRID_COLUMNS);
    let down = n.div_ceil(GRID_COLUMNS);
    let px = |k: usize| u32::try_from(k).unwrap_or(u32::MAX);
    let size = (
        CELL.0.saturating_mul(px(across)),
        CELL.1.saturating_mul(px(down)) + BAND_HEIGHT,
    );
    let ranges = Ranges::of(columns, scales);
    let fail = |message: String| PlotError::Draw {
        path: path.to_owned(),
        message,
    };
    match format {
        Format::Svg => draw(
            SVGBackend::new(path, size).into_drawing_area(),
            columns,
            &ranges,
            (down, across),
        ),
        Format::Png => draw(
            BitMapBackend::new(path, size).into_drawing_area(),
            columns,
            &ranges,
            (down, across),
        ),
    }
    .map_err(fail)
}

/// The axes' ranges of each column: time [s], then one y-range per panel.
struct Ranges(Vec<(f64, [(f64, f64); 3])>);

impl Ranges {
    /// Each column's own ranges, or (shared) their union in every column.
    fn of(columns: &[Column<'_>], scales: Scales) -> Ranges {
        let own: Vec<(f64, [(f64, f64); 3])> = columns
            .iter()
            .map(|c| {
                let t_end = c.rows.last().map_or(1.0, |r| r.t);
                let y = PANELS.each_ref().map(|p| {
                    let values = c
                        .rows
                        .iter()
                        .flat_map(|r| p.lines.iter().map(move |l| (l.value)(r)))
                        .chain(
                            p.bounds
                                .then_some([c.bounds.0, c.bounds.1])
                                .into_iter()
                                .flatten(),
                        );
                    span(values)
                });
                (t_end, y)
            })
            .collect();
        let padded = |(t_end, y): (f64, [(f64, f64); 3])| (t_end, y.map(pad));
        match scales {
            Scales::Own => Ranges(own.into_iter().map(padded).collect()),
            Scales::Shared => {
                let all = own
                    .iter()
                    .copied()
                    .reduce(|(ta, ya), (tb, yb)| {
                        let mut y = ya;
                        for (u, v) in y.iter_mut().zip(yb) {
                            *u = (u.0.min(v.0), u.1.max(v.1));
                        }
                        (ta.max(tb), y)
                    })
                    .map(padded);
                Ranges(all.map_or_else(Vec::new, |a| vec![a; own.len()]))
            }
        }
    }
}

/// The smallest and largest of `values`, (∞, −∞) for none.
fn span(values: impl Iterator<Item = f64>) -> (f64, f64) {
    values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
        (lo.min(v), hi.max(v))
    })
}

/// A range with a margin of 8 % (1 m-unit at least), so lines do not run
/// along the frame; [-1, 1] for an empty one.
fn pad((lo, hi): (f64, f64)) -> (f64, f64) {
    if !(lo.is_finite() && hi.is_finite()) {
        return (-1.0, 1.0);
    }
    let pad = ((hi - lo) * 0.08).max(1e-3);
    (lo - pad, hi + pad)
}

fn draw<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    columns: &[Column<'_>],
    ranges: &Ranges,
    grid: (usize, usize),
) -> Result<(), String> {
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    root.fill(&WHITE).map_err(e)?;
    let height = root.dim_in_pixel().1;
    let (cells, band) = root.split_vertically(height.saturating_sub(BAND_HEIGHT));
    let cells = cells.split_evenly(grid);
    for ((cell, column), (t_end, y)) in cells.iter().zip(columns).zip(&ranges.0) {
        let area = cell.titled(&column.label, (FONT, 22)).map_err(e)?;
        for ((panel_area, spec), y) in area.split_evenly((3, 1)).iter().zip(&PANELS).zip(y) {
            panel(panel_area, spec, column, *t_end, *y).map_err(e)?;
        }
    }
    shading_legend(&band, columns, ranges).map_err(e)?;
    root.present().map_err(e)
}

/// One panel: the event shading, for torque the bounds of 𝓕, the lines,
/// and beside the data its legend.
fn panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    spec: &Panel,
    column: &Column<'_>,
    t_end: f64,
    (y0, y1): (f64, f64),
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let width = area.dim_in_pixel().0;
    let (data, legend) = area.split_horizontally(width.saturating_sub(LEGEND_WIDTH));
    let mut chart = ChartBuilder::on(&data)
        .margin(6)
        .x_label_area_size(40)
        .y_label_area_size(58)
        .build_cartesian_2d(0.0..t_end, y0..y1)?;
    chart
        .configure_mesh()
        .x_desc("t [s]")
        .y_desc(spec.y_label)
        .light_line_style(WHITE.mix(0.0))
        .draw()?;
    for shade in &SHADES {
        chart.draw_series((shade.periods)(column.scenario).into_iter().map(|(a, b)| {
            Rectangle::new(
                [(a, y0), (b.min(t_end), y1)],
                shade.color.mix(SHADE_ALPHA).filled(),
            )
        }))?;
    }
    for line in spec.lines {
        chart.draw_series(LineSeries::new(
            decimate(&column.rows, line.value),
            line.color.stroke_width(line.width),
        ))?;
    }
    let bounds_style = BOUNDS_COLOR.stroke_width(1);
    if spec.bounds {
        for b in [column.bounds.0, column.bounds.1] {
            chart.draw_series(DashedLineSeries::new(
                [(0.0, b), (t_end, b)],
                6,
                4,
                bounds_style,
            ))?;
        }
    }
    // Beside the data, one entry a line: a stroke and its name; the bounds
    // last, dashed as drawn (𝓕 is not in every font a PNG is drawn with).
    let entries = spec
        .lines
        .iter()
        .map(|l| (l.label, l.color.stroke_width(2), false))
        .chain(spec.bounds.then_some(("F bounds", bounds_style, true)));
    for (k, (label, style, dashed)) in entries.enumerate() {
        let y = 18 + 22 * i32::try_from(k).unwrap_or(0);
        let strokes: &[(i32, i32)] = if dashed {
            &[(4, 12), (18, 26)]
        } else {
            &[(4, 26)]
        };
        for &(a, b) in strokes {
            legend.draw(&PathElement::new([(a, y), (b, y)], style))?;
        }
        legend.draw(&Text::new(label, (32, y - 8), (FONT, 15)))?;
    }
    Ok(())
}

/// The band under the grid: a swatch and a name for every kind of event
/// that some column shades within its time axis.
fn shading_legend<DB: DrawingBackend>(
    band: &DrawingArea<DB, Shift>,
    columns: &[Column<'_>],
    ranges: &Ranges,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let present = SHADES.iter().filter(|s| {
        columns.iter().zip(&ranges.0).any(|(c, (t_end, _))| {
            (s.periods)(c.scenario)
                .iter()
                .any(|&(start, _)| start < *t_end)
        })
    });
    let mut x = 70;
    for shade in present {
        let swatch = [(x, 10), (x + 28, 28)];
        band.draw(&Rectangle::new(
            swatch,
            shade.color.mix(SHADE_ALPHA).filled(),
        ))?;
        band.draw(&Rectangle::new(swatch, shade.color.stroke_width(1)))?;
        band.draw(&Text::new(shade.name, (x + 34, 11), (FONT, 16)))?;
        x += 200;
    }
    Ok(())
}

/// One line of a [`series`] plot: its legend and its value over a run.
#[derive(Clone, Debug)]
pub struct Series {
    /// The legend, e.g. `recorded`.
    pub label: String,
    /// The run; time is each row's `t` [s].
    pub rows: Vec<Row>,
    /// What of a row is drawn.
    pub value: fn(&Row) -> f64,
}

/// A panel of a [`series`] plot: a title, the y-axis and its lines.
#[derive(Clone, Debug)]
pub struct SeriesPanel {
    /// Over the panel.
    pub title: String,
    /// The y-axis' label, with its unit.
    pub y_label: &'static str,
    /// The lines: the first drawn wide, the others thin on it, so that
    /// lines that coincide stay visible.
    pub lines: Vec<Series>,
}

/// The colours of a [`series`] panel's lines, in turn.
const SERIES_COLORS: [RGBColor; 3] = [BLUE, RED, BLACK];

/// Draws `panels` one under the other into `path` (.svg or .png): lines
/// over time without a scenario, e.g. a recorded and a recomputed torque.
pub fn series(path: &Path, panels: &[SeriesPanel]) -> Result<(), PlotError> {
    let format = Format::of(path)?;
    let n = u32::try_from(panels.len().max(1)).unwrap_or(u32::MAX);
    let size = (CELL.0 + LEGEND_WIDTH, 300u32.saturating_mul(n));
    let fail = |message: String| PlotError::Draw {
        path: path.to_owned(),
        message,
    };
    match format {
        Format::Svg => draw_series(SVGBackend::new(path, size).into_drawing_area(), panels),
        Format::Png => draw_series(BitMapBackend::new(path, size).into_drawing_area(), panels),
    }
    .map_err(fail)
}

fn draw_series<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    panels: &[SeriesPanel],
) -> Result<(), String> {
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    root.fill(&WHITE).map_err(e)?;
    for (area, p) in root
        .split_evenly((panels.len().max(1), 1))
        .iter()
        .zip(panels)
    {
        let lines: Vec<(&Series, Vec<(f64, f64)>)> = p
            .lines
            .iter()
            .map(|l| (l, decimate(&l.rows, l.value)))
            .collect();
        let t_end = lines
            .iter()
            .filter_map(|(_, pts)| pts.last().map(|pt| pt.0))
            .fold(1e-3, f64::max);
        let (y0, y1) = pad(span(
            lines.iter().flat_map(|(_, pts)| pts.iter().map(|pt| pt.1)),
        ));
        let mut chart = ChartBuilder::on(area)
            .caption(&p.title, (FONT, 20))
            .margin(8)
            .x_label_area_size(40)
            .y_label_area_size(58)
            .build_cartesian_2d(0.0..t_end, y0..y1)
            .map_err(e)?;
        chart
            .configure_mesh()
            .x_desc("t [s]")
            .y_desc(p.y_label)
            .light_line_style(WHITE.mix(0.0))
            .draw()
            .map_err(e)?;
        for (k, ((line, pts), color)) in lines
            .into_iter()
            .zip(SERIES_COLORS.iter().cycle())
            .enumerate()
        {
            let style = color.stroke_width(if k == 0 { 3 } else { 1 });
            chart
                .draw_series(LineSeries::new(pts, style))
                .map_err(e)?
                .label(line.label.clone())
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], style));
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font((FONT, 15))
            .draw()
            .map_err(e)?;
    }
    root.present().map_err(e)
}

/// (t, value) for a line, reduced to the min and max of each bucket when
/// the run is longer than [`MAX_POINTS`].
fn decimate(run: &[Row], value: fn(&Row) -> f64) -> Vec<(f64, f64)> {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_telemetry_csv_is_split_by_joint_in_the_order_they_appear() {
        let csv = "t,qs,qx,tau,f,fd,state,joint\n\
                   0.0,1,2,3,4,5,1,elbow\n\
                   0.0,6,7,8,9,10,1,wrist\n\
                   0.001,11,12,13,14,15,1,elbow\n\
                   0.002,11,12,0,14,15,3,elbow\n";
        // The last, the stop's record (state 3, zero torque), is not drawn.
        let joints = read_joints(csv.as_bytes()).unwrap();
        let names: Vec<_> = joints.iter().map(|j| j.joint.as_deref()).collect();
        assert_eq!(names, [Some("elbow"), Some("wrist")]);
        assert_eq!(joints[0].rows.len(), 2);
        assert_eq!(joints[0].rows[1].t, 0.001);
        assert_eq!(joints[0].rows[1].f_d, 15.0);
        assert_eq!(joints[1].rows[0].q_s, 6.0);
    }

    #[test]
    fn a_csv_without_a_joint_column_is_one_joint_and_bad_cells_are_named() {
        let joints = read_joints("t,qs,qx,tau,f,fd,ux\n0,1,2,3,4,5,6\n".as_bytes()).unwrap();
        assert_eq!(joints.len(), 1);
        assert_eq!(joints[0].joint, None);
        assert_eq!(joints[0].rows.len(), 1);
        let empty = read_joints("t,qs,qx,tau,f,fd\n".as_bytes()).unwrap();
        assert_eq!(empty[0].rows.len(), 0);
        let err = read_joints("t,qs,qx,tau,f,fd\n0,1,x,3,4,5\n".as_bytes()).unwrap_err();
        assert_eq!(err.to_string(), "line 2: qx = \"x\" is not a number");
        let err = read_joints("t,q,qx,tau,f,fd\n".as_bytes()).unwrap_err();
        assert!(err.to_string().contains("found t,q,qx"), "{err}");
    }

    fn scenario() -> Scenario {
        crate::sim::RawScenario::parse("duration_s = 1.0\n[plant]\ninertia = 1.0\ndamping = 0.0\n")
            .unwrap()
            .validate()
            .unwrap()
    }

    fn column(scenario: &Scenario, tau: f64, t_end: f64, bounds: (f64, f64)) -> Column<'_> {
        let row = |t| Row {
            t,
            q_s: 0.0,
            q_x: 0.0,
            tau,
            f: 0.0,
            f_d: 0.0,
        };
        Column {
            label: String::new(),
            rows: vec![row(0.0), row(t_end)],
            bounds,
            scenario,
        }
    }

    #[test]
    fn shared_scales_are_the_union_of_the_columns_and_own_scales_are_not() {
        let sc = scenario();
        let columns = [
            column(&sc, 1.0, 2.0, (-7.5, 7.5)),
            column(&sc, 9.0, 4.0, (-3.0, 3.0)),
        ];
        let shared = Ranges::of(&columns, Scales::Shared);
        assert_eq!(shared.0.len(), 2);
        assert_eq!(shared.0[0], shared.0[1]);
        assert_eq!(shared.0[0].0, 4.0);
        // Torque: from 𝓕's −7.5 of the first to τ = 9 of the second.
        assert_eq!(shared.0[0].1[1], pad((-7.5, 9.0)));
        let own = Ranges::of(&columns, Scales::Own);
        assert_eq!(own.0[0].1[1], pad((-7.5, 7.5)));
        assert_eq!(own.0[1].1[1], pad((-3.0, 9.0)));
        assert_eq!(own.0[1].0, 4.0);
    }
}
