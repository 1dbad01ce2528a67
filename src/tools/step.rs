//! `tbac step`: the controller run open-loop over a recorded input trace.
//!
//! Reads CSV with the header `qs,f,fd` (q_s [rad], f [Nm], f_d [Nm]) and
//! writes CSV with the header `tau,qx,ux,a` (τ [Nm], q_x [rad], u_x [rad/s],
//! a [rad s]), one row per input row. The state starts at rest at the first
//! row's q_s. Numbers are written in the shortest form that reads back to
//! the same f64, so a run can be compared bit for bit.
//!
//! The whole output is held back until every row has been stepped: a bad
//! row fails the run with its line number and nothing is written, so a
//! partial result is never passed off as a whole one.

use crate::control::{Gains, Input, State, StepError};
use std::io::{Read, Write};

/// The input columns, in order.
pub const INPUT_HEADER: [&str; 3] = ["qs", "f", "fd"];
/// The output columns, in order.
pub const OUTPUT_HEADER: [&str; 4] = ["tau", "qx", "ux", "a"];

/// Why `tbac step` failed.
#[derive(Debug, thiserror::Error)]
pub enum StepCsvError {
    /// The first line is not `qs,f,fd`.
    #[error("line 1: expected the header `qs,f,fd`, found `{found}`")]
    Header {
        /// The header as read.
        found: String,
    },
    /// A data row is malformed or cannot be stepped.
    #[error("line {line}: {problem}")]
    Row {
        /// 1-based line number in the input.
        line: u64,
        /// What is wrong with it.
        problem: String,
    },
    /// Reading or writing failed.
    #[error(transparent)]
    Csv(#[from] csv::Error),
    /// Writing the result failed.
    #[error("cannot write the output: {0}")]
    Io(#[from] std::io::Error),
}

/// Steps `gains` over the CSV on `input` and writes the CSV result to
/// `output`. Returns the number of rows stepped.
pub fn run(gains: &Gains, input: impl Read, mut output: impl Write) -> Result<u64, StepCsvError> {
    let mut reader = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .flexible(true)
        .from_reader(input);
    let header = reader.headers()?;
    if header.iter().ne(INPUT_HEADER) {
        return Err(StepCsvError::Header {
            found: header.iter().collect::<Vec<_>>().join(","),
        });
    }
    let mut writer = csv::Writer::from_writer(Vec::new());
    writer.write_record(OUTPUT_HEADER)?;
    let mut state: Option<State> = None;
    let mut rows = 0;
    for record in reader.records() {
        let record = record?;
        let line = record.position().map_or(0, csv::Position::line);
        let row_error = |problem: String| StepCsvError::Row { line, problem };
        let sample = parse_row(&record).map_err(row_error)?;
        let prev = match state {
            Some(s) => s,
            None => State::at_rest(sample.q_s)
                .ok_or_else(|| row_error(format!("qs = {} is not finite", sample.q_s)))?,
        };
        let (next, d) = prev
            .step(gains, sample)
            .map_err(|e: StepError| row_error(e.to_string()))?;
        writer.serialize((d.tau, d.q_x, d.u_x, d.a))?;
        state = Some(next);
        rows += 1;
    }
    let bytes = writer.into_inner().map_err(|e| e.into_error())?;
    output.write_all(&bytes)?;
    output.flush()?;
    Ok(rows)
}

/// One data row as an input sample; every value must be a finite number.
fn parse_row(record: &csv::StringRecord) -> Result<Input, String> {
    if record.len() != INPUT_HEADER.len() {
        return Err(format!(
            "expected {} fields (qs,f,fd), found {}",
            INPUT_HEADER.len(),
            record.len()
        ));
    }
    let mut values = [0.0; 3];
    for ((value, text), name) in values.iter_mut().zip(record.iter()).zip(INPUT_HEADER) {
        *value = text
            .parse::<f64>()
            .map_err(|_| format!("{name} = {text:?} is not a number"))?;
        if !value.is_finite() {
            return Err(format!("{name} = {text} is not finite"));
        }
    }
    let [q_s, f, f_d] = values;
    Ok(Input { q_s, f, f_d })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::parse_controller;

    fn gains() -> Gains {
        parse_controller(include_str!("../../config/paper.toml"))
            .unwrap()
            .validate()
            .unwrap()
    }

    fn run_str(input: &str) -> Result<String, StepCsvError> {
        let mut out = Vec::new();
        run(&gains(), input.as_bytes(), &mut out)?;
        Ok(String::from_utf8(out).unwrap())
    }

    #[test]
    fn rows_in_rows_out() {
        let out = run_str("qs,f,fd\n0.1,0,0\n0.1,1,0\n0.1,2.5,-1\n").unwrap();
        let lines: Vec<_> = out.lines().collect();
        assert_eq!(lines[0], "tau,qx,ux,a");
        assert_eq!(lines.len(), 4);
        // At rest at the first row's q_s with no force: all zero but q_x.
        assert_eq!(lines[1], "0.0,0.1,0.0,0.0");
    }

    #[test]
    fn header_only_gives_header_only() {
        assert_eq!(run_str("qs,f,fd\n").unwrap(), "tau,qx,ux,a\n");
    }

    #[test]
    fn bad_header() {
        let e = run_str("q,f,fd\n0,0,0\n").unwrap_err().to_string();
        assert!(e.contains("line 1") && e.contains("q,f,fd"), "{e}");
        assert!(run_str("").is_err());
    }

    #[test]
    fn bad_rows_name_their_line_and_write_nothing() {
        for (input, needle) in [
            (
                "qs,f,fd\n0,0,0\n0,x,0\n",
                "line 3: f = \"x\" is not a number",
            ),
            ("qs,f,fd\n0,0,0\n0,0,0\n0,0\n", "line 4: expected 3 fields"),
            ("qs,f,fd\n0,0,NaN\n", "line 2: fd = NaN is not finite"),
            (
                "qs,f,fd\n0,0,0\n1e308,1e308,1e308\n",
                "line 3: the step overflowed",
            ),
        ] {
            let mut out = Vec::new();
            let e = run(&gains(), input.as_bytes(), &mut out).unwrap_err();
            assert!(e.to_string().contains(needle), "{e}");
            assert!(out.is_empty());
        }
    }
}
