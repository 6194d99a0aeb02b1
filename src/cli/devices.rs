//! `rpeod devices`: the V4L2 nodes with their formats, sizes and rates, as the keys of a
//! `v4l2:` camera URL.

use std::path::PathBuf;

use super::{Context, print_json};

#[derive(clap::Args)]
pub struct Args {
    /// Where to look for video* nodes.
    #[arg(long, value_name = "DIR", default_value = "/dev")]
    pub dir: PathBuf,
    /// One JSON line: the nodes with their formats, sizes and rates.
    #[arg(long)]
    pub json: bool,
}

pub fn run(_ctx: &Context, a: Args) -> anyhow::Result<()> {
    let devices = rpeod::camera::v4l2::list_devices(&a.dir);
    if a.json {
        return print_json(&devices);
    }
    print!("{}", rpeod::camera::v4l2::render(&a.dir, &devices));
    Ok(())
}
