//! Golden trees: seeded searches over a fake model compared against stored snapshots of the whole
//! tree (visit counts, Q values, children) in `tests/golden/`. The test only compares; after a
//! deliberate change of the search, regenerate with `cargo run -p lmap-planner --example
//! bless_golden` and review the diff.

#[path = "golden/cases.rs"]
mod cases;

use serde_json::Value;

/// Structural equality with a relative tolerance on numbers (float formatting round-trips, but
/// `ln`/`powf` may differ in the last bit across platforms).
fn close(a: &Value, b: &Value, path: &str) -> Result<(), String> {
    match (a, b) {
        (Value::Number(x), Value::Number(y)) => {
            let (x, y) = (
                x.as_f64().unwrap_or(f64::NAN),
                y.as_f64().unwrap_or(f64::NAN),
            );
            if (x - y).abs() <= 1e-9 * (1.0 + x.abs().max(y.abs())) {
                Ok(())
            } else {
                Err(format!("{path}: {x} != {y}"))
            }
        }
        (Value::Array(x), Value::Array(y)) => {
            if x.len() != y.len() {
                return Err(format!("{path}: length {} != {}", x.len(), y.len()));
            }
            for (i, (p, q)) in x.iter().zip(y).enumerate() {
                close(p, q, &format!("{path}[{i}]"))?;
            }
            Ok(())
        }
        (Value::Object(x), Value::Object(y)) => {
            if x.len() != y.len() {
                return Err(format!("{path}: fields differ"));
            }
            for (k, v) in x {
                let w = y.get(k).ok_or_else(|| format!("{path}.{k} missing"))?;
                close(v, w, &format!("{path}.{k}"))?;
            }
            Ok(())
        }
        _ if a == b => Ok(()),
        _ => Err(format!("{path}: {a} != {b}")),
    }
}

/// Every case against its stored tree; all mismatches at once.
#[test]
fn golden_trees_are_unchanged() {
    let mut changed = Vec::new();
    for name in cases::NAMES {
        let path = cases::golden_path(name);
        let text = std::fs::read_to_string(&path).unwrap_or_else(|_| {
            panic!(
                "{} is missing; create it with `cargo run -p lmap-planner --example bless_golden`",
                path.display()
            )
        });
        let want: Value = serde_json::from_str(&text).unwrap();
        if let Err(e) = close(&cases::case(name), &want, name) {
            changed.push(format!("golden tree {name} changed: {e}"));
        }
    }
    assert!(changed.is_empty(), "{}", changed.join("\n"));
}
