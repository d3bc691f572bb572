//! What the command line shows and parses, shared by its subcommands: progress bars and
//! `WIDTHxHEIGHT` sizes.

/// A progress bar on stderr for `n` steps of work (hidden when stderr is not a terminal).
pub fn progress(n: usize, what: &str) -> indicatif::ProgressBar {
    let pb = indicatif::ProgressBar::new(n as u64);
    pb.set_style(
        indicatif::ProgressStyle::with_template("{msg:>12} [{bar:40}] {pos}/{len} ({eta})")
            .expect("valid template")
            .progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    pb
}

/// Parses `WIDTHxHEIGHT` (at least 8x8).
pub fn parse_size(s: &str) -> Result<(usize, usize), String> {
    imaging::image::parse_size(s, 8)
}
