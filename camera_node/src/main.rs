use clap::Parser;

fn main() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| common::bus::LOG_FILTER.into()),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    let args = camera_node::Args::parse();
    let res = camera_node::stop_on_signals().and_then(|stop| camera_node::run(args, stop));
    if let Err(e) = res {
        eprintln!("camera_node: error: {e:#}");
        std::process::exit(1);
    }
}
