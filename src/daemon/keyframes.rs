//! The keyframe worker: keyframes made off the live path, on a thread of their own with a
//! renderer, a stream and a feature extractor of their own ([`KeyframeMaker`]), while the
//! tracking thread goes on tracking frames against the current keyframe.
//!
//! The tracking thread sends it jobs, which it does in the order sent: the submaps the
//! relocalizer renders (so that a keyframe asked for after a submap swap is a render of the
//! new submap, as one made on the tracking thread would be) and the poses to render
//! keyframes at. One keyframe is asked for at a time; the tracking thread collects it when
//! it is made, or waits for it when the keyframe it has no longer serves.

use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Instant;

use crossbeam::channel::{Receiver, Sender};

use crate::features::{FeatureError, FeatureExtractor};
use crate::geom::CameraToWorld;
use crate::gpu::Gpu;
use crate::loc::keyframe::{Keyframe, KeyframeMaker};
use crate::loc::relocalize::{RelocError, Relocalizer};
use crate::splat::Gaussian;

enum Job {
    Submap(Arc<Vec<Gaussian>>),
    Make {
        id: u64,
        pose: CameraToWorld,
        downsample: u32,
    },
}

/// A keyframe the worker made (or why it could not), and the seconds it took there.
pub struct Made {
    pub keyframe: Result<Keyframe, String>,
    pub seconds: f64,
}

/// Makes the worker's feature extractor on its own thread (an ONNX session is its own).
pub type MakeFeatures = Box<dyn FnOnce() -> Result<Box<dyn FeatureExtractor>, FeatureError> + Send>;

pub struct KeyframeWorker {
    jobs: Option<Sender<Job>>,
    made: Receiver<Made>,
    /// A keyframe asked for and not yet collected.
    pending: bool,
    alongside: bool,
    /// The version of the relocalizer's submap last sent ([`Relocalizer::submap`]).
    submap_version: u64,
    thread: Option<JoinHandle<()>>,
}

impl KeyframeWorker {
    /// Starts a worker that renders keyframes as `reloc` would: a [`KeyframeMaker`] of its
    /// camera and configuration, made on the worker's thread with the extractor `features`
    /// makes there; an error if it cannot be made.
    pub fn beside(
        gpu: &Gpu,
        reloc: &Relocalizer,
        features: MakeFeatures,
    ) -> Result<KeyframeWorker, RelocError> {
        let (cam, cfg) = (reloc.camera(), reloc.config().clone());
        let (jobs_tx, jobs_rx) = crossbeam::channel::unbounded::<Job>();
        let (made_tx, made_rx) = crossbeam::channel::bounded::<Made>(1);
        let (up_tx, up_rx) = crossbeam::channel::bounded::<Result<(), RelocError>>(1);
        let alongside = !gpu.info().host_cpu;
        let gpu = gpu.clone();
        let thread = std::thread::Builder::new()
            .name("gsreloc-keyframes".into())
            .spawn(move || {
                let maker = features()
                    .map_err(RelocError::from)
                    .and_then(|f| KeyframeMaker::new(&gpu, cam, cfg, f));
                match maker {
                    Ok(maker) => {
                        let _ = up_tx.send(Ok(()));
                        serve(maker, jobs_rx, made_tx);
                    }
                    Err(e) => {
                        let _ = up_tx.send(Err(e));
                    }
                }
            })
            .map_err(|e| RelocError::KeyframeWorker(format!("cannot start its thread: {e}")))?;
        match up_rx.recv() {
            Ok(Ok(())) => Ok(KeyframeWorker {
                jobs: Some(jobs_tx),
                made: made_rx,
                pending: false,
                alongside,
                submap_version: 0,
                thread: Some(thread),
            }),
            Ok(Err(e)) => Err(e),
            Err(_) => Err(RelocError::KeyframeWorker(
                "its thread ended while starting".into(),
            )),
        }
    }

    /// Whether the tracker goes on with frames while a keyframe is made (on a GPU), rather
    /// than waiting for it between frames: not where the device is the host's CPU, since
    /// there the render and the live path split the same cores. At 10 Hz on lavapipe (2
    /// cores) the live path kept running alongside took as many frames (118 against 114 of
    /// 238, 15 and 18 runs) at twice the latency (p95 168-289 ms against 96-131 ms).
    pub fn alongside(&self) -> bool {
        self.alongside
    }

    /// Keyframes are made alongside the live path, or not, whatever the device (for tests
    /// of either on one device).
    pub fn with_alongside(mut self, alongside: bool) -> KeyframeWorker {
        self.alongside = alongside;
        self
    }

    /// Whether a keyframe has been asked for and not yet collected.
    pub fn pending(&self) -> bool {
        self.pending
    }

    /// Keyframes asked for from now on are renders of `reloc`'s submap: sent when it has
    /// changed since it was last sent.
    pub fn follow_submap(&mut self, reloc: &Relocalizer) {
        let (gaussians, version) = reloc.submap();
        if version != self.submap_version {
            self.send(Job::Submap(Arc::clone(gaussians)));
            self.submap_version = version;
        }
    }

    /// Asks for a keyframe at `pose`; false (nothing asked) while one is pending.
    pub fn request(&mut self, id: u64, pose: CameraToWorld, downsample: u32) -> bool {
        if self.pending {
            return false;
        }
        self.pending = self.send(Job::Make {
            id,
            pose,
            downsample,
        });
        self.pending
    }

    /// The pending keyframe if it is made (with `wait`, once it is); None while it is not,
    /// or when none is pending.
    pub fn collect(&mut self, wait: bool) -> Option<Made> {
        if !self.pending {
            return None;
        }
        let got = match wait {
            true => self.made.recv().map_err(|_| true),
            false => self.made.try_recv().map_err(|e| e.is_disconnected()),
        };
        match got {
            Ok(made) => {
                self.pending = false;
                Some(made)
            }
            Err(false) => None,
            Err(true) => {
                self.pending = false;
                Some(Made {
                    keyframe: Err("its thread has stopped".into()),
                    seconds: 0.0,
                })
            }
        }
    }

    fn send(&self, job: Job) -> bool {
        self.jobs.as_ref().is_some_and(|j| j.send(job).is_ok())
    }
}

impl Drop for KeyframeWorker {
    fn drop(&mut self) {
        // Closing the job channel ends the worker after the job it is on.
        self.jobs = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The worker's loop: every job in order, until the tracking thread drops its sender.
fn serve(mut maker: KeyframeMaker, jobs: Receiver<Job>, made: Sender<Made>) {
    let mut loaded: Result<(), String> = Err("no submap has been loaded".into());
    for job in jobs {
        match job {
            Job::Submap(gaussians) => {
                loaded = maker.load(&gaussians).map_err(|e| e.to_string());
            }
            Job::Make {
                id,
                pose,
                downsample,
            } => {
                let t = Instant::now();
                let keyframe = loaded
                    .clone()
                    .and_then(|()| maker.make(id, &pose, downsample).map_err(|e| e.to_string()));
                let seconds = t.elapsed().as_secs_f64();
                if made.send(Made { keyframe, seconds }).is_err() {
                    break;
                }
            }
        }
    }
}
