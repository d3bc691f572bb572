//! `expo`: parses the command line, sets up logging, and hands over to `launch::run`.

use clap::Parser;

fn main() {
    node::init_logging();
    let cli = launch::Cli::parse();
    if let Err(e) = launch::run(cli) {
        eprintln!("error: {e}");
        for cause in e.chain().skip(1) {
            eprintln!("  caused by: {cause}");
        }
        std::process::exit(1);
    }
}
