use clap::Parser;

fn main() {
    let args = camera_node::Args::parse();
    // A recording that stopped at a failed write ends the run with an error (status 1) once the
    // camera has been controlled to the end: the user's data is not whole.
    node::node_main("camera_node", |stop| camera_node::run(args, stop)?.check_recordings());
}
