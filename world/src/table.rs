//! Plain-text tables with aligned columns, as `seam` prints them: every column's title and
//! width are given once, for the header and every row.

use std::fmt::{self, Write as _};

/// A column: its title and width. A `Left` column pads on the right, a `Right` one on the
/// left.
#[derive(Clone, Copy, Debug)]
pub enum Col {
    /// Left-aligned.
    Left(&'static str, usize),
    /// Right-aligned.
    Right(&'static str, usize),
}

/// A table being written: the header first, then a line per row.
#[derive(Debug)]
pub struct Table {
    columns: &'static [Col],
    text: String,
}

impl Table {
    /// A table of `columns`, with its header written.
    #[must_use]
    pub fn new(columns: &'static [Col]) -> Table {
        let mut t = Table {
            columns,
            text: String::new(),
        };
        let titles: Vec<&dyn fmt::Display> = columns
            .iter()
            .map(|c| match c {
                Col::Left(title, _) | Col::Right(title, _) => title as &dyn fmt::Display,
            })
            .collect();
        t.row(&titles);
        t
    }

    /// Writes a row: one cell per column, each as its `Display` writes it, then padded.
    pub fn row(&mut self, cells: &[&dyn fmt::Display]) {
        for (i, (column, cell)) in self.columns.iter().zip(cells).enumerate() {
            if i > 0 {
                self.text.push(' ');
            }
            let cell = cell.to_string();
            let _ = match *column {
                Col::Left(_, w) => write!(self.text, "{cell:<w$}"),
                Col::Right(_, w) => write!(self.text, "{cell:>w$}"),
            };
        }
        self.text.push('\n');
    }

    /// Writes an empty line (between groups of rows).
    pub fn gap(&mut self) {
        self.text.push('\n');
    }

    /// The text written.
    #[must_use]
    pub fn finish(self) -> String {
        self.text
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_and_rows_share_the_columns() {
        const COLUMNS: &[Col] = &[Col::Left("name", 6), Col::Right("value", 7)];
        let mut t = Table::new(COLUMNS);
        t.row(&[&"a", &format!("{:.2}", 1.5)]);
        t.gap();
        t.row(&[&"longer!", &12]);
        assert_eq!(
            t.finish(),
            "name     value\na         1.50\n\nlonger!      12\n"
        );
    }
}
