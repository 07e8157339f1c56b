//! `vtp dashboard`: the live fleet page.

use crate::service_cmd::{BusArgs, init_logging, runtime, shutdown_on_signal};
use anyhow::{Context, Result};
use std::net::SocketAddr;
use vtp_bus::BusMode;
use vtp_dashboard::DashboardConfig;

/// `vtp dashboard`.
#[derive(clap::Args)]
pub struct DashboardArgs {
    /// Where the page is served. Loopback by default: the page shows the
    /// whole fleet to whoever reaches it, so another address needs
    /// --open-to-network.
    #[arg(long, default_value = "127.0.0.1:8080", value_name = "ADDR:PORT")]
    listen: SocketAddr,
    /// Serve the page beyond this machine (anyone who reaches --listen
    /// reads the fleet's state; nothing on the page changes it).
    #[arg(long)]
    open_to_network: bool,
    #[command(flatten)]
    bus: BusArgs,
}

pub fn dashboard(args: &DashboardArgs) -> Result<()> {
    init_logging();
    if !args.listen.ip().is_loopback() && !args.open_to_network {
        anyhow::bail!(
            "--listen {}: not a loopback address, and the page shows the whole fleet to whoever reaches it; add --open-to-network if that is meant, or serve on 127.0.0.1 and reach it through ssh -L",
            args.listen
        );
    }
    let identity = args.bus.service_identity(vtp_proto::auth::Role::Viewer)?;
    let bus = args
        .bus
        .config(BusMode::Client, &[], &["tcp/127.0.0.1:7447"])?;
    let runtime = runtime()?;
    let shutdown = shutdown_on_signal(&runtime);
    runtime.block_on(async {
        let listener = tokio::net::TcpListener::bind(args.listen)
            .await
            .with_context(|| {
                format!(
                    "cannot serve the page on {}: is another program using that port? (--listen another)",
                    args.listen
                )
            })?;
        let session = vtp_bus::open(&bus).await?;
        eprintln!(
            "dashboard: http://{} for the fleet via {} (Ctrl-C stops)",
            listener.local_addr()?,
            bus.connect.join(", ")
        );
        vtp_dashboard::run(
            DashboardConfig {
                listener,
                keys: bus.keys(),
                identity: identity.map(std::sync::Arc::new),
            },
            session.clone(),
            shutdown,
        )
        .await?;
        session.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
        eprintln!("dashboard: stopped");
        Ok(())
    })
}
