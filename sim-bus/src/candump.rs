//! The `candump -L` log format: `(sec.usec) iface ID#DATA`, one frame a line.
//!
//! The timestamp is a hal [`Instant`] written with six fractional digits; the frame uses the
//! compact notation of [`CanFrame`]'s `Display`/`FromStr`, CAN FD frames included
//! (`001##18000800000000800`: `##`, a flags digit, 1 for bit-rate switch, then the data). Logs written here can be replayed
//! with `canplayer` and logs from `candump -L` read back.

use core::fmt;
use seam_hal::can::CanFrame;
use seam_hal::Instant;
use std::string::String;
use std::vec::Vec;

/// One logged frame.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LogEntry {
    /// When the frame was delivered (end of its transmission).
    pub time: Instant,
    /// The bus (interface) name.
    pub iface: String,
    /// The frame.
    pub frame: CanFrame,
}

impl fmt::Display for LogEntry {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "({}) {} {}", self.time, self.iface, self.frame)
    }
}

/// Writes entries as a candump log, one line each with a trailing newline.
#[must_use]
pub fn format_log(entries: &[LogEntry]) -> String {
    use fmt::Write;
    let mut out = String::new();
    for e in entries {
        // Writing into a String cannot fail.
        let _ = writeln!(out, "{e}");
    }
    out
}

/// Why a log line could not be read.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum ParseLogError {
    /// The line does not start with a `(sec.usec)` timestamp.
    #[error("line does not start with a (sec.usec) timestamp")]
    MissingTimestamp,
    /// The timestamp is not `digits.six-digits`.
    #[error("timestamp is not sec.usec with six fractional digits")]
    BadTimestamp,
    /// No interface name after the timestamp.
    #[error("no interface name after the timestamp")]
    MissingIface,
    /// No frame after the interface name.
    #[error("no frame after the interface name")]
    MissingFrame,
    /// The frame is not in `ID#DATA` notation.
    #[error("frame is not in ID#DATA notation")]
    BadFrame,
    /// Text follows the frame.
    #[error("unexpected text after the frame")]
    TrailingText,
}

/// A malformed line in a log, with its 1-based line number.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[error("candump log line {line}: {error}")]
pub struct LogLineError {
    /// 1-based line number.
    pub line: usize,
    /// What is wrong with it.
    pub error: ParseLogError,
}

/// Parses one `(sec.usec) iface ID#DATA` line (surrounding whitespace is ignored).
///
/// # Errors
/// [`ParseLogError`] says which part of the line is malformed.
pub fn parse_line(line: &str) -> Result<LogEntry, ParseLogError> {
    let line = line.trim();
    let rest = line
        .strip_prefix('(')
        .ok_or(ParseLogError::MissingTimestamp)?;
    let (stamp, rest) = rest
        .split_once(')')
        .ok_or(ParseLogError::MissingTimestamp)?;
    let time = parse_timestamp(stamp)?;
    let mut fields = rest.split_ascii_whitespace();
    let iface = fields.next().ok_or(ParseLogError::MissingIface)?;
    let frame = fields.next().ok_or(ParseLogError::MissingFrame)?;
    if fields.next().is_some() {
        return Err(ParseLogError::TrailingText);
    }
    let frame: CanFrame = frame.parse().map_err(|_| ParseLogError::BadFrame)?;
    Ok(LogEntry {
        time,
        iface: iface.into(),
        frame,
    })
}

fn parse_timestamp(stamp: &str) -> Result<Instant, ParseLogError> {
    let (sec, usec) = stamp.split_once('.').ok_or(ParseLogError::BadTimestamp)?;
    let digits = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
    if !digits(sec) || usec.len() != 6 || !digits(usec) {
        return Err(ParseLogError::BadTimestamp);
    }
    let sec: u64 = sec.parse().map_err(|_| ParseLogError::BadTimestamp)?;
    let usec: u64 = usec.parse().map_err(|_| ParseLogError::BadTimestamp)?;
    let us = sec
        .checked_mul(1_000_000)
        .and_then(|s| s.checked_add(usec))
        .ok_or(ParseLogError::BadTimestamp)?;
    Ok(Instant::from_micros(us))
}

/// Parses a whole log; blank lines are skipped.
///
/// # Errors
/// The first malformed line, with its number.
pub fn parse_log(text: &str) -> Result<Vec<LogEntry>, LogLineError> {
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| parse_line(l).map_err(|error| LogLineError { line: i + 1, error }))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_a_real_candump_line() {
        let e = parse_line("(1797148432.792715) vcan0 201#0F0001020304").unwrap();
        assert_eq!(e.time, Instant::from_micros(1_797_148_432_792_715));
        assert_eq!(e.iface, "vcan0");
        assert_eq!(e.frame.raw_id(), 0x201);
        assert_eq!(
            embedded_can::Frame::data(&e.frame),
            &[0x0F, 0x00, 0x01, 0x02, 0x03, 0x04]
        );
        assert_eq!(e.to_string(), "(1797148432.792715) vcan0 201#0F0001020304");
    }

    #[test]
    fn round_trip() {
        let entries = vec![
            LogEntry {
                time: Instant::from_micros(55),
                iface: "arm".into(),
                frame: CanFrame::new_standard(0x080, &[]).unwrap(),
            },
            LogEntry {
                time: Instant::from_micros(1_000_190),
                iface: "head".into(),
                frame: CanFrame::new_standard(0x181, &[0x27, 0x12, 0xE8, 0x03, 0, 0]).unwrap(),
            },
        ];
        let text = format_log(&entries);
        assert_eq!(
            text,
            "(0.000055) arm 080#\n(1.000190) head 181#2712E8030000\n"
        );
        assert_eq!(parse_log(&text).unwrap(), entries);
    }

    #[test]
    fn fd_frames_round_trip() {
        let id = embedded_can::StandardId::new(0x001).unwrap();
        let mit = [0x80, 0x00, 0x80, 0x00, 0x00, 0x00, 0x08, 0x00];
        let entries = vec![
            LogEntry {
                time: Instant::from_micros(56),
                iface: "can0".into(),
                frame: CanFrame::new_fd(id, &mit, true).unwrap(),
            },
            LogEntry {
                time: Instant::from_micros(203),
                iface: "can0".into(),
                frame: CanFrame::new_fd(id, &[0xAB; 12], false).unwrap(),
            },
        ];
        let text = format_log(&entries);
        assert_eq!(
            text,
            "(0.000056) can0 001##18000800000000800\n\
             (0.000203) can0 001##0ABABABABABABABABABABABAB\n"
        );
        assert_eq!(parse_log(&text).unwrap(), entries);
        // As candump -L writes an FD frame with bit-rate switch.
        let e = parse_line("(1797148432.792715) can1 123##1DEADBEEF").unwrap();
        assert!(e.frame.is_fd() && e.frame.bit_rate_switch());
        assert_eq!(
            embedded_can::Frame::data(&e.frame),
            &[0xDE, 0xAD, 0xBE, 0xEF]
        );
        assert_eq!(
            parse_line("(0.000001) can0 001##1ABC"),
            Err(ParseLogError::BadFrame)
        );
    }

    #[test]
    fn malformed_lines_are_named() {
        use ParseLogError::*;
        for (line, err) in [
            ("0.000001 can0 080#", MissingTimestamp),
            ("(0.000001 can0 080#", MissingTimestamp),
            ("(0.0001) can0 080#", BadTimestamp),
            ("(x.000001) can0 080#", BadTimestamp),
            ("(1) can0 080#", BadTimestamp),
            ("(0.000001)", MissingIface),
            ("(0.000001) can0", MissingFrame),
            ("(0.000001) can0 080", BadFrame),
            ("(0.000001) can0 800#00", BadFrame),
            ("(0.000001) can0 080# extra", TrailingText),
        ] {
            assert_eq!(parse_line(line), Err(err), "{line}");
        }
        let err = parse_log("(0.000001) can0 080#\n\n(0.000002) can0 zz\n").unwrap_err();
        assert_eq!(
            err,
            LogLineError {
                line: 3,
                error: BadFrame
            }
        );
        assert_eq!(
            err.to_string(),
            "candump log line 3: frame is not in ID#DATA notation"
        );
    }
}
