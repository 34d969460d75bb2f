//! Subcommands of the `lamvs` binary that live in the library (so tests and
//! other tools can call them): argument structs (clap) and their runners.

pub mod bench;
pub mod demo;
pub mod eval;
pub mod export;
pub mod forward;
pub mod fuse;
pub mod import;
pub mod infer;
pub mod render;
pub mod train;

/// Parses an image size `HxW` (e.g. `128x160`) for `--size` options.
pub fn parse_size(text: &str) -> Result<(usize, usize), String> {
    let (h, w) = text
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("expected HxW (e.g. 128x160), got `{text}`"))?;
    let parse = |s: &str| {
        s.trim()
            .parse::<usize>()
            .map_err(|_| format!("expected HxW with integer sides, got `{text}`"))
    };
    let (h, w) = (parse(h)?, parse(w)?);
    let max = crate::check::MAX_SIDE;
    if !(1..=max).contains(&h) || !(1..=max).contains(&w) {
        return Err(format!("expected sides of 1..={max} pixels, got `{text}`"));
    }
    Ok((h, w))
}

#[cfg(test)]
mod tests {
    #[test]
    fn sizes_parse_as_height_by_width() {
        assert_eq!(super::parse_size("64x96"), Ok((64, 96)));
        assert_eq!(super::parse_size("128X160"), Ok((128, 160)));
        assert!(super::parse_size("128").is_err());
        assert!(super::parse_size("ax96").is_err());
        assert!(super::parse_size("0x96").is_err());
        assert!(super::parse_size("99999x96").is_err());
    }
}
