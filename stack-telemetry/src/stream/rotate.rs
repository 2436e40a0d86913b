//! Rotation of a run's streamed files: a new part every so much plant time or every so many bytes, each part a
//! complete file (the CSV's header, the MCAP's schemas) named `<stem>-0000.<ext>`, `<stem>-0001.<ext>`, ...
//! Without rotation there is one part, `<stem>.<ext>`.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::sink::SinkError;

/// When a streamed file starts a new part.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Rotation {
    /// Every so many seconds of plant time.
    Every { seconds: f64 },
    /// Once a part holds this many bytes.
    Size { bytes: u64 },
}

/// A `--rotate` value that is not a duration or a size.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "--rotate {value:?}: {reason}; give a duration (90s, 30m, 1h) or a size (512MiB, 1GiB, 100MB), at least 1s or 64KiB"
)]
pub struct RotationParseError {
    pub value: String,
    pub reason: &'static str,
}

impl Rotation {
    /// Parses `1h`, `30m`, `90s`, `512MiB`, `2GiB`, `100MB`, `64KiB`.
    pub fn parse(text: &str) -> Result<Self, RotationParseError> {
        let error = |reason| RotationParseError { value: text.to_owned(), reason };
        let trimmed = text.trim();
        let split = trimmed.find(|c: char| !(c.is_ascii_digit() || c == '.')).ok_or_else(|| error("no unit"))?;
        let (number, unit) = trimmed.split_at(split);
        let number: f64 = number.parse().map_err(|_| error("not a number"))?;
        if !(number.is_finite() && number > 0.0) {
            return Err(error("must be positive"));
        }
        let seconds = |factor: f64| Rotation::Every { seconds: number * factor };
        let bytes = |factor: f64| Rotation::Size { bytes: (number * factor).round() as u64 };
        let rotation = match unit {
            "s" => seconds(1.0),
            "m" | "min" => seconds(60.0),
            "h" => seconds(3600.0),
            "d" => seconds(86_400.0),
            "KiB" => bytes(1024.0),
            "MiB" => bytes(1024.0 * 1024.0),
            "GiB" => bytes(1024.0 * 1024.0 * 1024.0),
            "kB" | "KB" => bytes(1e3),
            "MB" => bytes(1e6),
            "GB" => bytes(1e9),
            _ => return Err(error("unknown unit")),
        };
        match rotation {
            Rotation::Every { seconds } if seconds < 1.0 => Err(error("too short")),
            Rotation::Size { bytes } if bytes < 64 * 1024 => Err(error("too small")),
            rotation => Ok(rotation),
        }
    }
}

/// The names of a streamed file's parts.
#[derive(Debug, Clone, PartialEq)]
pub struct PartNames {
    pub dir: PathBuf,
    pub stem: &'static str,
    pub ext: &'static str,
    /// Rotated: numbered parts; otherwise one file.
    pub numbered: bool,
}

impl PartNames {
    /// The path of part `part`.
    pub fn path(&self, part: u32) -> PathBuf {
        if self.numbered {
            self.dir.join(format!("{}-{part:04}.{}", self.stem, self.ext))
        } else {
            self.dir.join(format!("{}.{}", self.stem, self.ext))
        }
    }
}

/// A text file written line by line that starts a new part (with the header line again) as its [`Rotation`] says.
pub struct RotatingText {
    names: PartNames,
    rotation: Option<Rotation>,
    header: String,
    out: BufWriter<File>,
    part: u32,
    bytes: u64,
    part_start_s: f64,
}

fn create(path: &Path) -> Result<BufWriter<File>, SinkError> {
    let file = File::create(path).map_err(|source| SinkError::Write { path: path.to_path_buf(), source })?;
    Ok(BufWriter::with_capacity(256 * 1024, file))
}

impl RotatingText {
    /// Creates the first part and writes `header` (a line without its newline) into it.
    pub fn create(
        dir: &Path,
        stem: &'static str,
        ext: &'static str,
        rotation: Option<Rotation>,
        header: String,
    ) -> Result<Self, SinkError> {
        let names = PartNames { dir: dir.to_path_buf(), stem, ext, numbered: rotation.is_some() };
        let out = create(&names.path(0))?;
        let mut text = Self { names, rotation, header, out, part: 0, bytes: 0, part_start_s: 0.0 };
        text.write_header()?;
        Ok(text)
    }

    fn write_header(&mut self) -> Result<(), SinkError> {
        let line = format!("{}\n", self.header);
        self.out.write_all(line.as_bytes()).map_err(|source| self.error(source))?;
        self.bytes = line.len() as u64;
        Ok(())
    }

    fn error(&self, source: std::io::Error) -> SinkError {
        SinkError::Write { path: self.names.path(self.part), source }
    }

    /// Whether the next line, at plant time `time_s`, starts a new part.
    pub fn due(&self, time_s: f64) -> bool {
        match self.rotation {
            None => false,
            Some(Rotation::Every { seconds }) => time_s - self.part_start_s >= seconds - 1e-9,
            Some(Rotation::Size { bytes }) => self.bytes >= bytes,
        }
    }

    /// Closes the current part and starts the next, whose first line is at plant time `time_s`.
    pub fn rotate(&mut self, time_s: f64) -> Result<u32, SinkError> {
        self.out.flush().map_err(|source| self.error(source))?;
        self.part += 1;
        self.out = create(&self.names.path(self.part))?;
        self.part_start_s = time_s;
        self.write_header()?;
        Ok(self.part)
    }

    /// Appends `line` (without its newline).
    pub fn write_line(&mut self, line: &[u8]) -> Result<(), SinkError> {
        let written = self.out.write_all(line).and_then(|()| self.out.write_all(b"\n"));
        written.map_err(|source| self.error(source))?;
        self.bytes += line.len() as u64 + 1;
        Ok(())
    }

    /// The current part's number.
    pub fn part(&self) -> u32 {
        self.part
    }

    /// Writes out what is buffered.
    pub fn flush(&mut self) -> Result<(), SinkError> {
        self.out.flush().map_err(|source| self.error(source))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotations_parse_and_bad_ones_name_the_value() {
        let cases = [
            ("1h", Rotation::Every { seconds: 3600.0 }),
            ("30m", Rotation::Every { seconds: 1800.0 }),
            ("90s", Rotation::Every { seconds: 90.0 }),
            ("512MiB", Rotation::Size { bytes: 512 << 20 }),
            ("1.5GiB", Rotation::Size { bytes: 3 << 29 }),
            ("100MB", Rotation::Size { bytes: 100_000_000 }),
        ];
        for (text, expected) in cases {
            assert_eq!(Rotation::parse(text), Ok(expected), "{text}");
        }
        for bad in ["", "1", "h", "-1h", "0s", "1x", "10KiB", "0.5s", "1e3s"] {
            let error = Rotation::parse(bad).expect_err(bad).to_string();
            assert!(error.contains(&format!("{bad:?}")), "{bad}: {error}");
        }
    }

    #[test]
    fn a_rotated_file_starts_each_part_with_its_header() {
        let dir = std::env::temp_dir().join(format!("rotate-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let mut text = RotatingText::create(&dir, "t", "csv", Some(Rotation::Every { seconds: 1.0 }), "seq,t".into())
            .expect("creates");
        for seq in 0..25u64 {
            let time = seq as f64 * 0.1;
            if text.due(time) {
                text.rotate(time).expect("rotates");
            }
            text.write_line(format!("{seq},{time}").as_bytes()).expect("writes");
        }
        text.flush().expect("flushes");
        let parts: Vec<String> =
            (0..3).map(|p| std::fs::read_to_string(dir.join(format!("t-{p:04}.csv"))).expect("part")).collect();
        assert!(!dir.join("t-0003.csv").exists());
        let rows: Vec<&str> = parts.iter().flat_map(|p| p.lines().skip(1)).collect();
        assert_eq!(rows.len(), 25, "every line in exactly one part");
        assert!(parts.iter().all(|p| p.starts_with("seq,t\n")));
        assert_eq!(parts[1].lines().nth(1), Some("10,1"), "a part starts at its second");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
