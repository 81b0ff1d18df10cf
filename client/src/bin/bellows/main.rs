//! `bellows`: the command-line tool for bellows joints.
//!
//! The `model` commands run offline on the joint model alone; the commands
//! that talk to a server arrive with the server.

mod model_cmd;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// Shape sensing for bellows-driven continuum joints.
#[derive(Debug, Parser)]
#[command(name = "bellows", version, propagate_version = true)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Offline model computations: the paper's tables, inductances, sensor design.
    #[command(subcommand)]
    Model(model_cmd::ModelCommand),
}

/// Exit code for a command that ran but failed (bad input, numerical failure).
const EXIT_FAILED: u8 = 1;

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Model(cmd) => model_cmd::run(cmd),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("bellows: {e:#}");
            ExitCode::from(EXIT_FAILED)
        }
    }
}
