use clap::Parser;

fn main() {
    let args = camera_node::Args::parse();
    node::node_main("camera_node", |stop| camera_node::run(args, stop));
}
