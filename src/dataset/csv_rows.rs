//! Row-level reading of EuRoC's comma-separated files with line-numbered errors.

use std::path::Path;

use super::DatasetError;
use crate::types::TimestampNs;

/// One data row: its 1-based line number in the file and its trimmed fields.
pub struct Row {
    pub line: u64,
    pub fields: csv::StringRecord,
}

/// Reads every data row of an EuRoC CSV (lines starting with `#` are headers), checking that each
/// row has between `min_cols` and `max_cols` fields.
pub fn read_rows(path: &Path, min_cols: usize, max_cols: usize) -> Result<Vec<Row>, DatasetError> {
    let file = std::fs::File::open(path).map_err(|e| DatasetError::io(path, e))?;
    let mut reader = csv::ReaderBuilder::new()
        .has_headers(false)
        .comment(Some(b'#'))
        .trim(csv::Trim::All)
        .flexible(true)
        .from_reader(std::io::BufReader::new(file));
    let mut rows = Vec::new();
    let mut record = csv::StringRecord::new();
    loop {
        match reader.read_record(&mut record) {
            Ok(false) => break,
            Ok(true) => {}
            Err(e) => {
                let line = e.position().map(|p| p.line()).unwrap_or(0);
                return Err(DatasetError::parse(
                    path,
                    line,
                    format!("unreadable row: {e}"),
                ));
            }
        }
        let line = record.position().map(|p| p.line()).unwrap_or(0);
        if record.len() == 1 && record[0].is_empty() {
            continue; // blank line
        }
        if record.len() < min_cols || record.len() > max_cols {
            let want = if min_cols == max_cols {
                format!("{min_cols}")
            } else {
                format!("{min_cols} to {max_cols}")
            };
            return Err(DatasetError::parse(
                path,
                line,
                format!(
                    "expected {want} comma-separated fields, found {}",
                    record.len()
                ),
            ));
        }
        rows.push(Row {
            line,
            fields: record.clone(),
        });
    }
    Ok(rows)
}

impl Row {
    /// Field `i` as an integer nanosecond timestamp.
    pub fn timestamp(&self, path: &Path, i: usize) -> Result<TimestampNs, DatasetError> {
        let f = &self.fields[i];
        f.parse::<TimestampNs>().map_err(|_| {
            DatasetError::parse(
                path,
                self.line,
                format!(
                    "field {} `{f}` is not an integer timestamp in nanoseconds",
                    i + 1
                ),
            )
        })
    }

    /// Field `i` as a finite float.
    pub fn float(&self, path: &Path, i: usize) -> Result<f64, DatasetError> {
        let f = &self.fields[i];
        match f.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            Ok(_) => Err(DatasetError::parse(
                path,
                self.line,
                format!("field {} is `{f}`, not a finite number", i + 1),
            )),
            Err(_) => Err(DatasetError::parse(
                path,
                self.line,
                format!("field {} `{f}` is not a number", i + 1),
            )),
        }
    }
}

/// Checks that timestamps strictly increase, naming the first offending line.
pub fn check_increasing(
    path: &Path,
    stamps: impl IntoIterator<Item = (u64, TimestampNs)>,
) -> Result<(), DatasetError> {
    let mut prev: Option<TimestampNs> = None;
    for (line, t) in stamps {
        if let Some(p) = prev
            && t <= p
        {
            return Err(DatasetError::parse(
                path,
                line,
                format!(
                    "timestamp {t} is not after the previous row's {p} (timestamps must strictly increase)"
                ),
            ));
        }
        prev = Some(t);
    }
    Ok(())
}
