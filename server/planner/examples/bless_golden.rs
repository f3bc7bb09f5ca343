//! Writes the golden trees of `tests/golden.rs` anew: the deliberate act after a change of the
//! search that is meant to change them. Review the diff of `tests/golden/*.json` before
//! committing. Usage: `cargo run -p lmap-planner --example bless_golden`.

#[path = "../tests/golden/cases.rs"]
mod cases;

fn main() -> std::io::Result<()> {
    for name in cases::NAMES {
        let path = cases::golden_path(name);
        let text = serde_json::to_string_pretty(&cases::case(name))? + "\n";
        std::fs::write(&path, text)?;
        println!("wrote {}", path.display());
    }
    Ok(())
}
