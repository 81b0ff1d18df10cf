//! `bellows`: the command-line tool for bellows joints.
//!
//! The `model` commands run offline on the joint model alone; `joints`,
//! `joint` and `pose` talk to a running bellowsd.
//!
//! Exit codes: 0 success, 1 failure, 2 usage or invalid argument, 3 server
//! unavailable, 4 not authenticated, 5 permission denied, 6 not found.

mod calib_cmd;
mod control_cmd;
mod experiment_cmd;
mod model_cmd;
mod plot;
mod runs_cmd;
mod server_cmd;

use std::process::ExitCode;

use clap::{CommandFactory, FromArgMatches, Parser, Subcommand};

/// `--joint NAME`, as every command that acts on one joint takes it.
#[derive(Debug, Clone, clap::Args)]
pub struct JointArg {
    /// Joint name.
    #[arg(long = "joint", value_name = "NAME", default_value = "joint0")]
    pub name: String,
}

impl std::ops::Deref for JointArg {
    type Target = str;
    fn deref(&self) -> &str {
        &self.name
    }
}

impl std::fmt::Display for JointArg {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.name)
    }
}

/// Shape sensing for bellows-driven continuum joints.
#[derive(Debug, Parser)]
#[command(name = "bellows", version, propagate_version = true)]
struct Cli {
    #[command(flatten)]
    server: server_cmd::ServerArgs,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Offline model computations: the paper's tables, inductances, sensor design.
    #[command(subcommand)]
    Model(model_cmd::ModelCommand),
    /// The joints a server owns.
    Joints(server_cmd::JointsArgs),
    /// One joint's state and counters.
    Joint(server_cmd::JointArgs),
    /// The latest pose, or a live stream of them with --follow.
    Pose(server_cmd::PoseArgs),
    /// Raw codes, frequencies, inductances and quality flags.
    Raw(server_cmd::RawArgs),
    /// The joint's device: LDC1614 configuration, reconnect.
    #[command(subcommand)]
    Device(server_cmd::DeviceCommand),
    /// Versioned calibrations: list, show, upload, export, import, activate, rollback, fit, capture, plot.
    #[command(subcommand)]
    Calib(calib_cmd::CalibCommand),
    /// Closed-loop control: configuration, open-loop pressures, Stop, holding a setpoint.
    #[command(subcommand)]
    Control(control_cmd::ControlCommand),
    /// The paper's experiments on the simulated joint, in virtual time.
    #[command(subcommand)]
    Experiment(experiment_cmd::ExperimentCommand),
    /// Run logs: start, stop, list, show, read, export, plot, reestimate, delete.
    #[command(subcommand)]
    Runs(runs_cmd::RunsCommand),
}

/// Exit code for a command that ran but failed (bad input, numerical failure).
const EXIT_FAILED: u8 = 1;

/// Every command takes negative numbers as values (`--duration -5` gets a
/// range error, not "unexpected argument"), and every list-valued flag a
/// leading minus (`--c1 -0.01,0,0`).
fn signed_values(mut cmd: clap::Command) -> clap::Command {
    cmd = cmd.allow_negative_numbers(true);
    let lists: Vec<String> = cmd.get_arguments().filter(|a| a.get_value_delimiter().is_some()).map(|a| a.get_id().to_string()).collect();
    for id in lists {
        cmd = cmd.mut_arg(id, |a| a.allow_hyphen_values(true));
    }
    let subs: Vec<String> = cmd.get_subcommands().map(|c| c.get_name().to_string()).collect();
    for name in subs {
        cmd = cmd.mut_subcommand(name, signed_values);
    }
    cmd
}

/// Whether a failure is only that stdout was closed (`bellows runs read 5 | head`).
fn is_broken_pipe(message: &str) -> bool {
    message.contains("Broken pipe") || message.contains("os error 32")
}

fn main() -> ExitCode {
    // A closed stdout ends the command quietly, as ripgrep does, rather than
    // with println!'s panic (exit 101).
    let default_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let payload = info.payload();
        let msg = payload.downcast_ref::<String>().map(String::as_str).or_else(|| payload.downcast_ref::<&str>().copied()).unwrap_or("");
        if is_broken_pipe(msg) {
            std::process::exit(0);
        }
        default_hook(info)
    }));
    let matches = signed_values(Cli::command()).get_matches();
    let cli = match Cli::from_arg_matches(&matches) {
        Ok(c) => c,
        Err(e) => e.exit(),
    };
    let result = match cli.command {
        Command::Model(cmd) => model_cmd::run(cmd).map_err(|e| (EXIT_FAILED, format!("{e:#}"))),
        Command::Experiment(c) => match c {
            experiment_cmd::ExperimentCommand::Calibrate(a) => experiment_cmd::run_calibrate(a),
            experiment_cmd::ExperimentCommand::Lateral(a) => experiment_cmd::run_lateral(a),
            experiment_cmd::ExperimentCommand::Track(a) => experiment_cmd::run_track(a, &cli.server),
            experiment_cmd::ExperimentCommand::Robustness(a) => experiment_cmd::run_robustness(a),
        }
        // A server call's failure keeps its code (a server that is down is 3, not 1).
        .map_err(|e| (e.downcast_ref::<bellows_client::ClientError>().map_or(EXIT_FAILED, server_cmd::exit_code), format!("{e:#}"))),
        Command::Joints(a) => server_cmd::run(server_cmd::joints(&cli.server, a)),
        Command::Joint(a) => server_cmd::run(server_cmd::joint(&cli.server, a)),
        Command::Pose(a) => server_cmd::run(server_cmd::pose(&cli.server, a)),
        Command::Raw(a) => server_cmd::run(server_cmd::raw(&cli.server, a)),
        Command::Device(c) => server_cmd::run_watched(&cli.server, server_cmd::device(&cli.server, c)),
        Command::Calib(c) => server_cmd::run_watched(&cli.server, calib_cmd::run(&cli.server, c)),
        Command::Control(c) => server_cmd::run_watched(&cli.server, control_cmd::run(&cli.server, c)),
        Command::Runs(c) => server_cmd::run_watched(&cli.server, runs_cmd::run(&cli.server, c)),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err((_, message)) if is_broken_pipe(&message) => ExitCode::SUCCESS,
        Err((code, message)) => {
            eprintln!("bellows: {message}");
            ExitCode::from(code)
        }
    }
}

#[cfg(test)]
mod tests {
    use clap::CommandFactory;

    /// clap checks a command's definition only when it is parsed; this checks all of them.
    #[test]
    fn every_command_is_well_formed() {
        super::signed_values(super::Cli::command()).debug_assert();
    }

    #[test]
    fn negative_numbers_and_vectors_parse_as_values() {
        use clap::FromArgMatches;
        let parse = |args: &[&str]| {
            let m = super::signed_values(super::Cli::command()).try_get_matches_from(args).map_err(|e| e.to_string())?;
            super::Cli::from_arg_matches(&m).map(|_| ()).map_err(|e| e.to_string())
        };
        let mutual = ["bellows", "model", "mutual", "--c1", "-0.01,0,0", "--n1", "0,0,-1", "--r1", "0.01"];
        parse(&[&mutual[..], &["--c2", "0,-0.02,0", "--n2", "0,0,1", "--r2", "0.01"]].concat()).expect("negative vectors");
        parse(&["bellows", "calib", "capture", "--duration-s", "-5"]).expect("a negative duration reaches the range check");
        parse(&["bellows", "model", "section", "--u-deg", "-10", "--v-rad", "-0.1"]).expect("negative angles");
        parse(&["bellows", "control", "pressures", "--pressures-kpa", "-1,200,200,200"])
            .expect("a negative pressure reaches the server's check");
        parse(&["bellows", "control", "hold", "--u-deg", "-10", "--seconds", "1"]).expect("a negative angle");
    }
}
