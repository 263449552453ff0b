//! `gsreloc keygen` and `gsreloc sign`: the keys and signatures of signed maps
//! (`gsreloc::map::signature`).

use std::path::PathBuf;

use gsreloc::map::signature;

#[derive(clap::Args, Debug)]
pub struct KeygenArgs {
    /// Writes PREFIX.key (the secret key, mode 0600) and PREFIX.pub; neither may exist.
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(clap::Args, Debug)]
pub struct SignArgs {
    /// The tile set to sign (every file in it is covered).
    #[arg(long)]
    pub map: PathBuf,
    /// The secret key file (from `gsreloc keygen`).
    #[arg(long)]
    pub key: PathBuf,
}

pub fn keygen(a: &KeygenArgs) -> anyhow::Result<()> {
    let with = |ext: &str| {
        let mut p = a.out.clone().into_os_string();
        p.push(ext);
        PathBuf::from(p)
    };
    let (secret, public) = (with(".key"), with(".pub"));
    signature::generate(&secret, &public).map_err(anyhow::Error::msg)?;
    println!(
        "wrote {} (secret) and {}",
        secret.display(),
        public.display()
    );
    Ok(())
}

pub fn sign(a: &SignArgs) -> anyhow::Result<()> {
    let key = signature::read_signing_key(&a.key).map_err(anyhow::Error::msg)?;
    signature::sign(&a.map, &key).map_err(anyhow::Error::msg)?;
    println!(
        "signed {} ({})",
        a.map.display(),
        a.map.join(signature::SIGNATURE_FILE).display()
    );
    Ok(())
}

/// Refuses the map at `map` unless `trusted` (a public key file) signed it as it is.
#[cfg_attr(not(feature = "opencv"), allow(dead_code))] // only the tracker (OpenCV builds) opens maps so
pub fn check_trusted(map: &std::path::Path, trusted: Option<&PathBuf>) -> anyhow::Result<()> {
    if let Some(path) = trusted {
        let key = signature::read_verifying_key(path).map_err(anyhow::Error::msg)?;
        signature::verify(map, &key).map_err(anyhow::Error::msg)?;
        tracing::info!(
            "{}: signed by the trusted key {}",
            map.display(),
            path.display()
        );
    }
    Ok(())
}
