//! `seam`: configuration, closed-loop simulation.

use clap::{Parser, Subcommand};
use seam_cli::report::{emit, sim_table};
use seam_controller::Method;
use seam_daemon::ConfigArg;
use seam_world::config_file;
use seam_world::sim::{run_methods, SimOptions};
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "seam",
    version,
    about = "Smooth execution of action chunks on CAN actuators"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Robot configuration.
    Config {
        #[command(subcommand)]
        action: ConfigAction,
    },
    /// Run the closed loop in virtual time: a chunk source behind the authenticated link
    /// (over a simulated network), the controller, simulated CAN buses and drives.
    Sim {
        /// sync, async, async-blend, simple, infer, train, or all.
        #[arg(long, default_value = "all")]
        method: String,
        /// Virtual seconds per method.
        #[arg(long, default_value_t = 20.0)]
        seconds: f64,
        /// Seed for the source and the buses.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[command(flatten)]
        config: ConfigArg,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
        /// Write every CAN frame of every bus in candump format (one file; with `all`, the
        /// method name is inserted before the extension).
        #[arg(long)]
        can_log: Option<PathBuf>,
        /// Chunk source: `reference` (the reference world action model) or `scripted`.
        #[arg(long, default_value = "reference")]
        source: String,
        /// Probability that the simulated network loses a datagram, each direction.
        #[arg(long, default_value_t = 0.0)]
        loss: f64,
        /// A fault with the controller in the loop, `KIND@SECONDS[:ARG...]` (repeatable):
        /// bus-off@T:BUS, frame-loss@T:BUS:P, frame-corrupt@T:BUS:P, babble@T:BUS,
        /// heartbeat-stop@T:JOINT, drive-fault@T:JOINT:over-temperature|encoder-loss|silent|reboot,
        /// estop@T, policy-crash@T, link-down@T:SECONDS, clock-step@T:MS; reset@T is the
        /// operator's fault reset.
        #[arg(long)]
        fault: Vec<String>,
        /// Record the session to an MCAP file for `seam replay` and for people (Foxglove);
        /// with `all`, the method name is inserted before the extension.
        #[arg(long)]
        record: Option<PathBuf>,
    },
    /// Replay a recorded session into a new controller in virtual time and compare every
    /// frame and datagram it sends with the recording, bit for bit.
    Replay {
        /// The recording (`seam sim --record`, `seam run --record`).
        file: PathBuf,
        /// The link key file of a session recorded on a real link.
        #[arg(long)]
        key: Option<PathBuf>,
    },
    /// The daemon: the controller in a real-time loop (SocketCAN or simulated drives).
    Run(seam_daemon::Args),
    /// Simulated CiA 402 drives and MIT motors on real CAN interfaces.
    Drives(seam_daemon::drives_host::Args),
    /// Set MIT motors' zero where they stand (only ever on this command).
    Zero(seam_daemon::zero::Args),
    /// The policy server: the reference model behind the link.
    Serve(seam_daemon::serve::Args),
    /// Offline inter-chunk error analysis.
    Analyze(seam_cli::analyze::Args),
    /// Closed-loop evaluation of the methods on simulated tasks.
    Eval(seam_cli::eval::Args),
    /// The default robot, one task, all six methods: a table and figures.
    Demo(seam_cli::demo::Args),
    /// Every fault kind once with the controller in the loop: reaction, time to rest,
    /// violations.
    Faults(seam_cli::faults::Args),
}

#[derive(Subcommand)]
enum ConfigAction {
    /// Print the resolved configuration.
    Show {
        #[command(flatten)]
        config: ConfigArg,
        /// JSON output.
        #[arg(long)]
        json: bool,
    },
    /// Print what the master reads and writes in every drive at start-up, in order.
    Commissioning {
        #[command(flatten)]
        config: ConfigArg,
    },
    /// Print a DBC database of the configured PDO layouts (for cantools and the like).
    Dbc {
        #[command(flatten)]
        config: ConfigArg,
        /// Only this bus's drives (needed where a node id has two layouts on two buses).
        #[arg(long)]
        bus: Option<String>,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Config {
            action: ConfigAction::Show { config, json },
        } => config
            .load()
            .and_then(|c| emit(&config_file::show(&c, json)?)),
        Command::Config {
            action: ConfigAction::Commissioning { config },
        } => config
            .load()
            .and_then(|c| emit(&seam_world::commissioning::text(&c).map_err(|e| e.to_string())?)),
        Command::Config {
            action: ConfigAction::Dbc { config, bus },
        } => config
            .load()
            .and_then(|c| emit(&seam_world::dbc::text(&c, bus.as_deref())?)),
        Command::Sim {
            method,
            seconds,
            seed,
            config,
            json,
            can_log,
            source,
            loss,
            fault,
            record,
        } => (|| {
            let c = config.load()?;
            let ms = seam_world::eval::methods(&method)?;
            let kind = seam_world::source::SourceKind::from_name(&source)
                .ok_or_else(|| format!("unknown source {source:?}: reference or scripted"))?;
            if !(seconds > 0.0 && seconds.is_finite()) {
                return Err("--seconds must be positive".to_string());
            }
            if !(0.0..=1.0).contains(&loss) {
                return Err("--loss must be within [0, 1]".to_string());
            }
            // The method is set to each of `ms` in turn.
            let mut opts = SimOptions::new(Method::Sync, seconds, seed);
            opts.net.loss = loss;
            opts.faults = seam_world::faults::resolve_all(&fault, &c)?;
            let reports = run_methods(&c, &ms, &opts, kind, can_log.as_deref(), record.as_deref())?;
            if json {
                let v = match reports.as_slice() {
                    [one] => serde_json::to_value(one),
                    all => serde_json::to_value(all),
                }
                .map_err(|e| e.to_string())?;
                emit(&(serde_json::to_string_pretty(&v).map_err(|e| e.to_string())? + "\n"))
            } else {
                emit(&format!(
                    "seam sim: {} DoF, {} s per method, seed {seed}, servo {} Hz, frames {} Hz, H {}, s {}, d_est {}, source {}, link in the loop\n{}",
                    c.dof(), seconds, c.servo_hz, c.frame_hz, c.h, c.s, c.d_est, kind.as_str(),
                    sim_table(&reports)
                ))
            }
        })(),
        Command::Replay { file, key } => (|| {
            let key = key.map(|k| seam_daemon::read_key(&k)).transpose()?;
            let r = seam_world::record::replay(&seam_world::record::read_file(&file)?, key)?;
            let line = format!("{}: {r}", file.display());
            match r.difference {
                None => emit(&(line + "\n")),
                Some(_) => Err(line),
            }
        })(),
        Command::Run(a) => seam_daemon::main(a),
        Command::Drives(a) => seam_daemon::drives_host::main(a),
        Command::Zero(a) => seam_daemon::zero::main(a),
        Command::Serve(a) => seam_daemon::serve::main(a),
        Command::Analyze(a) => seam_cli::analyze::main(a),
        Command::Eval(a) => seam_cli::eval::main(a),
        Command::Demo(a) => seam_cli::demo::main(a),
        Command::Faults(a) => seam_cli::faults::main(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("seam: {e}");
            ExitCode::FAILURE
        }
    }
}
