use clap::Parser;

fn main() {
    let args = learner_node::Args::parse();
    node::node_main("learner_node", |stop| learner_node::run(args, stop));
}
