//! Reading JSON Lines files, plain or gzip, with line numbers for every error.

use super::ReplayError;
use flate2::read::MultiGzDecoder;
use serde::de::DeserializeOwned;
use std::fs::File;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};

/// A JSON Lines reader that knows its file and line, for error messages.
pub struct JsonLines {
    file: PathBuf,
    reader: Box<dyn BufRead>,
    line_no: usize,
    buf: String,
}

impl JsonLines {
    /// Opens `path`; gzip is recognised by its magic bytes `1f 8b`, whatever the name.
    pub fn open(path: &Path) -> Result<Self, ReplayError> {
        let io_err = |source| ReplayError::Io {
            file: path.to_path_buf(),
            source,
        };
        let file = BufReader::new(File::open(path).map_err(io_err)?);
        Self::from_reader(path, Box::new(file))
    }

    /// Reads `bytes` as the file `name` (plain or gzip, as [`JsonLines::open`]).
    pub fn from_bytes(name: &Path, bytes: Vec<u8>) -> Result<Self, ReplayError> {
        Self::from_reader(name, Box::new(std::io::Cursor::new(bytes)))
    }

    fn from_reader(path: &Path, mut input: Box<dyn BufRead>) -> Result<Self, ReplayError> {
        let io_err = |source| ReplayError::Io {
            file: path.to_path_buf(),
            source,
        };
        let gzip = input.fill_buf().map_err(io_err)?.starts_with(&[0x1f, 0x8b]);
        let reader: Box<dyn BufRead> = if gzip {
            Box::new(BufReader::new(MultiGzDecoder::new(input)))
        } else {
            input
        };
        Ok(Self {
            file: path.to_path_buf(),
            reader,
            line_no: 0,
            buf: String::new(),
        })
    }

    /// An error at `line` of this file.
    pub fn malformed(&self, line: usize, message: String) -> ReplayError {
        ReplayError::Malformed {
            file: self.file.clone(),
            line,
            message,
        }
    }

    /// The file being read.
    pub fn file(&self) -> &Path {
        &self.file
    }

    /// The next line as raw JSON with its 1-based number, or `None` at the end of the file.
    pub fn next_value(&mut self) -> Result<Option<(usize, serde_json::Value)>, ReplayError> {
        match self.next_text()? {
            None => Ok(None),
            Some(line) => {
                let value = serde_json::from_str(&self.buf)
                    .map_err(|e| self.malformed(line, format!("not valid JSON: {e}")))?;
                Ok(Some((line, value)))
            }
        }
    }

    /// The next line of a trajectory's body with its number and its `type` field ("" when
    /// it has none); the end of the file is an error there, reported at line `last` (the
    /// last line read), since a whole trajectory closes with an end line.
    pub fn next_record(
        &mut self,
        last: usize,
    ) -> Result<(usize, String, serde_json::Value), ReplayError> {
        let Some((line, value)) = self.next_value()? else {
            return Err(self.malformed(
                last,
                "the file ends without an end line (truncated?)".into(),
            ));
        };
        let kind = value
            .get("type")
            .and_then(|v| v.as_str())
            .unwrap_or("")
            .to_string();
        Ok((line, kind, value))
    }

    /// The next line parsed as `T`, or `None` at the end of the file.
    pub fn next_as<T: DeserializeOwned>(
        &mut self,
        what: &str,
    ) -> Result<Option<(usize, T)>, ReplayError> {
        match self.next_value()? {
            None => Ok(None),
            Some((line, value)) => Ok(Some((line, parse_as(&self.file, line, value, what)?))),
        }
    }

    fn next_text(&mut self) -> Result<Option<usize>, ReplayError> {
        self.buf.clear();
        let mut bytes = Vec::new();
        let read = self.reader.read_until(b'\n', &mut bytes).map_err(|e| {
            self.malformed(
                self.line_no + 1,
                format!("read failed (truncated or corrupt file?): {e}"),
            )
        })?;
        if read == 0 {
            return Ok(None);
        }
        self.line_no += 1;
        if bytes.last() != Some(&b'\n') {
            return Err(self.malformed(
                self.line_no,
                "the last line has no newline: the file is truncated".into(),
            ));
        }
        bytes.pop();
        if bytes.last() == Some(&b'\r') {
            bytes.pop();
        }
        self.buf = String::from_utf8(bytes)
            .map_err(|_| self.malformed(self.line_no, "not UTF-8 text".into()))?;
        if self.buf.trim().is_empty() {
            return Err(self.malformed(self.line_no, "blank line".into()));
        }
        Ok(Some(self.line_no))
    }
}

/// Deserialises a parsed line into `T`, naming the file and line on failure.
pub fn parse_as<T: DeserializeOwned>(
    file: &Path,
    line: usize,
    value: serde_json::Value,
    what: &str,
) -> Result<T, ReplayError> {
    serde_json::from_value(value).map_err(|e| ReplayError::Malformed {
        file: file.to_path_buf(),
        line,
        message: format!("not a valid {what} line: {e}"),
    })
}
