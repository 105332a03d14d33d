//! The analyses behind `seam analyze` (the reference model's pairs, or a file's: JSON lines
//! or a session recording) and its chunk-pairs file (`--input`, `--write-pairs`): JSON
//! lines, one pair of consecutive chunks per line.
//!
//! `{"method":"train","h":24,"dof":20,"s":4,"d_est":8,"groups":[["arm",0,14],["torso",14,2],
//! ["head",16,2],["gripper",18,2]],"a":[[..dof..],..h..],"b":[[..],..]}`: `a` is chunk n,
//! `b` chunk n+1 observed s frames later; `a`/`b` may also be flat `h·dof` arrays; `method`
//! (default `"recorded"`) and `groups` (default one component `"all"`) are optional; blank
//! and `#` lines are skipped; every line shares h, dof, s, d_est and groups. Numbers are
//! read with a correctly rounded parser, so every `f64` [`pair_to_json`] writes reads back
//! bit for bit. See `seam_policy::analysis` for what is computed from them.

use seam_policy::analysis::{
    analyze_pairs, analyze_reference, reference_pairs, Analysis, ChunkPair, GroupSpan, PairLayout,
    ReferenceOptions,
};
use seam_policy::{ModelConfig, ReferencePolicy};
use serde_json::{json, Value};
use std::path::Path;

/// One pair as a single JSON line (no trailing newline), frames as nested arrays.
#[must_use]
pub fn pair_to_json(pair: &ChunkPair) -> String {
    let l = &pair.layout;
    let frames = |v: &[f64]| -> Value {
        Value::Array(
            v.chunks(l.dof.max(1))
                .map(|f| Value::Array(f.iter().map(|x| json!(x)).collect()))
                .collect(),
        )
    };
    let groups: Vec<Value> = l
        .groups
        .iter()
        .map(|g| json!([g.name, g.start, g.len]))
        .collect();
    json!({
        "method": pair.method,
        "h": l.h,
        "dof": l.dof,
        "s": l.s,
        "d_est": l.d_est,
        "groups": groups,
        "a": frames(&pair.a),
        "b": frames(&pair.b),
    })
    .to_string()
}

/// What kind of JSON value `v` is, for messages.
fn kind(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    }
}

/// A non-negative integer that fits `usize` (`24` or `24.0`).
fn as_index(v: &Value) -> Option<usize> {
    if let Some(n) = v.as_u64() {
        return usize::try_from(n).ok();
    }
    match v.as_f64() {
        Some(x) if x >= 0.0 && x.fract() == 0.0 && x <= 9.007_199_254_740_992e15 => {
            Some(x as usize)
        }
        _ => None,
    }
}

fn field_usize(o: &Value, key: &str) -> Result<usize, String> {
    let v = o.get(key).ok_or(format!("missing \"{key}\""))?;
    as_index(v).ok_or(format!(
        "\"{key}\" must be a non-negative integer, found {}",
        describe(v)
    ))
}

fn describe(v: &Value) -> String {
    match v {
        Value::Number(x) => format!("{x}"),
        Value::String(s) => format!("{s:?}"),
        other => kind(other).to_owned(),
    }
}

fn chunk_values(v: Option<&Value>, key: &str, h: usize, dof: usize) -> Result<Vec<f64>, String> {
    let Some(Value::Array(arr)) = v else {
        return Err(match v {
            None => format!("missing \"{key}\""),
            Some(other) => format!("\"{key}\" must be an array, found {}", kind(other)),
        });
    };
    let number = |x: &Value, at: &str| -> Result<f64, String> {
        match x.as_f64() {
            Some(n) => Ok(n),
            None => Err(format!(
                "\"{key}\"{at} must be a number, found {}",
                describe(x)
            )),
        }
    };
    let want = h.saturating_mul(dof);
    if !arr.is_empty() && arr.iter().all(Value::is_array) {
        if arr.len() != h {
            return Err(format!(
                "\"{key}\" has {} frames, expected h = {h}",
                arr.len()
            ));
        }
        let mut out = Vec::with_capacity(want);
        for (j, f) in arr.iter().enumerate() {
            let Value::Array(f) = f else {
                return Err(format!("\"{key}\"[{j}] must be an array"));
            };
            if f.len() != dof {
                return Err(format!(
                    "\"{key}\"[{j}] has {} values, expected dof = {dof}",
                    f.len()
                ));
            }
            for (d, x) in f.iter().enumerate() {
                out.push(number(x, &format!("[{j}][{d}]"))?);
            }
        }
        Ok(out)
    } else {
        if arr.len() != want {
            return Err(format!(
                "\"{key}\" has {} values, expected h*dof = {want} (or h arrays of dof)",
                arr.len()
            ));
        }
        arr.iter()
            .enumerate()
            .map(|(i, x)| number(x, &format!("[{i}]")))
            .collect()
    }
}

fn parse_group(i: usize, g: &Value) -> Result<GroupSpan, String> {
    let bad = || {
        format!(
            "groups[{i}] must be [name, start, length], found {}",
            describe(g)
        )
    };
    let Value::Array(items) = g else {
        return Err(bad());
    };
    match items.as_slice() {
        [Value::String(name), start, len] => match (as_index(start), as_index(len)) {
            (Some(start), Some(len)) => Ok(GroupSpan {
                name: name.clone(),
                start,
                len,
            }),
            _ => Err(format!(
                "groups[{i}]: start and length must be non-negative integers"
            )),
        },
        _ => Err(bad()),
    }
}

fn parse_line(line: &str) -> Result<ChunkPair, String> {
    let v: Value = serde_json::from_str(line).map_err(|e| format!("not JSON: {e}"))?;
    if !v.is_object() {
        return Err(format!("not a JSON object but {}", kind(&v)));
    }
    let h = field_usize(&v, "h")?;
    let dof = field_usize(&v, "dof")?;
    let s = field_usize(&v, "s")?;
    let d_est = field_usize(&v, "d_est")?;
    let method = match v.get("method") {
        None | Some(Value::Null) => "recorded".to_owned(),
        Some(Value::String(m)) if !m.is_empty() => m.clone(),
        Some(m) => {
            return Err(format!(
                "\"method\" must be a non-empty string, found {}",
                describe(m)
            ))
        }
    };
    let groups = match v.get("groups") {
        None | Some(Value::Null) => Vec::new(),
        Some(Value::Array(gs)) => gs
            .iter()
            .enumerate()
            .map(|(i, g)| parse_group(i, g))
            .collect::<Result<Vec<_>, _>>()?,
        Some(g) => return Err(format!("\"groups\" must be an array, found {}", kind(g))),
    };
    let layout = PairLayout {
        h,
        dof,
        s,
        d_est,
        groups,
    };
    layout.validate().map_err(|e| e.to_string())?;
    let a = chunk_values(v.get("a"), "a", h, dof)?;
    let b = chunk_values(v.get("b"), "b", h, dof)?;
    let pair = ChunkPair {
        method,
        layout,
        a,
        b,
    };
    pair.validate().map_err(|e| e.to_string())?;
    Ok(pair)
}

/// Parses a JSON-lines file of chunk pairs.
///
/// # Errors
/// `line N: what is wrong`, for the first bad line (malformed JSON, missing or mistyped
/// fields, wrong lengths, non-finite values, a layout differing from the first line's), or
/// a message when there is no pair at all.
pub fn parse_pairs(text: &str) -> Result<Vec<ChunkPair>, String> {
    let mut out: Vec<ChunkPair> = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let t = line.trim();
        if t.is_empty() || t.starts_with('#') {
            continue;
        }
        let pair = parse_line(t).map_err(|e| format!("line {}: {e}", i + 1))?;
        if let Some(first) = out.first() {
            if first.layout != pair.layout {
                return Err(format!(
                    "line {}: h, dof, s, d_est or groups differ from the first pair's",
                    i + 1
                ));
            }
        }
        out.push(pair);
    }
    if out.is_empty() {
        return Err("no chunk pairs in the file".into());
    }
    Ok(out)
}

/// What `seam analyze` draws from the reference model.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ReferenceSpec {
    /// Pairs per method.
    pub pairs: usize,
    /// Seed.
    pub seed: u64,
    /// Euler steps.
    pub steps: usize,
    /// Execution horizon, frames.
    pub s: usize,
    /// Planned delay, frames.
    pub d_est: usize,
    /// Factor on every group's kernel amplitude.
    pub spread_scale: f64,
    /// Denoise in raw joint units (no action normalisation).
    pub raw_units: bool,
}

impl ReferenceSpec {
    /// `pairs` pairs, seed `seed`, 10 Euler steps, s = 4, d_est = 8, spread scale 1.
    #[must_use]
    pub fn new(pairs: usize, seed: u64) -> Self {
        ReferenceSpec {
            pairs,
            seed,
            steps: 10,
            s: 4,
            d_est: 8,
            spread_scale: 1.0,
            raw_units: false,
        }
    }

    fn policy(&self) -> Result<ReferencePolicy, String> {
        if self.steps == 0 {
            return Err("--steps must be at least 1".into());
        }
        if !(self.spread_scale.is_finite() && self.spread_scale > 0.0) {
            return Err("--spread-scale must be positive".into());
        }
        let mut config = ModelConfig::default_robot();
        for g in &mut config.groups {
            g.amplitude *= self.spread_scale;
        }
        config.normalise = !self.raw_units;
        ReferencePolicy::new(config, self.steps).map_err(|e| e.to_string())
    }

    fn options(&self) -> ReferenceOptions {
        ReferenceOptions::new(self.pairs, self.seed, self.s, self.d_est)
    }
}

/// The reference model's analysis.
///
/// # Errors
/// A message for the user (bad `s`/`d_est`, zero steps, bad spread scale).
pub fn run_reference(spec: &ReferenceSpec) -> Result<Analysis, String> {
    analyze_reference(&spec.policy()?, &spec.options()).map_err(|e| e.to_string())
}

/// The reference pairs of [`run_reference`] in the JSON-lines format, one line per pair.
///
/// # Errors
/// As [`run_reference`].
pub fn reference_jsonl(spec: &ReferenceSpec) -> Result<String, String> {
    let p = spec.policy()?;
    let mut out = String::new();
    reference_pairs(&p, &spec.options(), |pair| {
        out.push_str(&pair_to_json(&pair));
        out.push('\n');
    })
    .map_err(|e| e.to_string())?;
    Ok(out)
}

/// The analysis of a file of recorded pairs: JSON lines, or the chunks a session
/// recording (`.mcap`) received.
///
/// # Errors
/// A message for the user, naming the file (and the pair).
pub fn analyze_file(path: &Path) -> Result<Analysis, String> {
    let pairs = if path.extension().is_some_and(|e| e == "mcap") {
        let session = crate::record::read_file(path)?;
        crate::record::pairs(&session).map_err(|e| format!("{}: {e}", path.display()))?
    } else {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        parse_pairs(&text).map_err(|e| format!("{}: {e}", path.display()))?
    };
    analyze_pairs(&pairs).map_err(|(i, e)| match i {
        Some(i) => format!("{}: pair {}: {e}", path.display(), i + 1),
        None => format!("{}: no pairs", path.display()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A pair written by [`pair_to_json`] reads back bit for bit, whatever its values.
    #[test]
    fn every_f64_reads_back_bit_for_bit() {
        let xs = [
            0.1,
            1.0 / 3.0,
            f64::MAX,
            f64::MIN_POSITIVE,
            -2.225_073_858_507_201e-308,
            0.607_016_444_206_237_8,
            f64::from(0.123_456_79_f32),
            5e-324,
        ];
        let layout = PairLayout {
            h: xs.len(),
            dof: 1,
            s: 1,
            d_est: 1,
            groups: Vec::new(),
        };
        let pair = ChunkPair {
            method: "x".into(),
            layout,
            a: xs.to_vec(),
            b: xs.iter().rev().copied().collect(),
        };
        let back = parse_pairs(&pair_to_json(&pair)).unwrap();
        assert_eq!(back.len(), 1);
        for (x, y) in back[0]
            .a
            .iter()
            .chain(&back[0].b)
            .zip(pair.a.iter().chain(&pair.b))
        {
            assert_eq!(x.to_bits(), y.to_bits());
        }
    }
}
