use clap::Parser;

fn main() {
    let args = actor_node::Args::parse();
    node::node_main("actor_node", |stop| actor_node::run(args, stop));
}
