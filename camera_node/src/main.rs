use clap::Parser;

fn main() {
    let args = camera_node::Args::parse();
    bus::node_main("camera_node", |stop| camera_node::run(args, stop));
}
