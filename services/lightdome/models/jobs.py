"""Boundary models of the processing pipeline: job requests, parameters, status and progress events."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from lightdome.core.reflectance import DIFFUSE_MODELS, FAMILY_NAMES

JobState = Literal["queued", "running", "succeeded", "failed", "cancelled"]
STAGES = ("prepare", "silhouettes", "carve", "align", "patches", "blocks", "fill", "finalise")


class PipelineParams(BaseModel):
    """Parameters of one processing job (all have defaults suited to the paper's can)."""

    model_config = ConfigDict(extra="forbid")
    patch_size: int = Field(14, ge=2, le=64, description="S: patches are S×S texels")
    n_patches: int | None = Field(
        None, ge=1, le=20000, description="number of patches the mesh is cut into; null (the default): "
        "chosen from the capture so that texels are √2 finer than the camera's pixels on the object "
        "(about 1,800 for the simulated can at 640×480; see docs/pipeline.md)")
    block_size: int | None = Field(
        None, ge=1, le=4096, description="patches per chord task (= store chunk along P); null (the default): "
        "32, or fewer where a block's observations of every frame would pass 256 MiB (beyond about 1,100 "
        "frames of 14² patches), so a worker's memory does not grow with the frames (docs/pipeline.md)")
    voxel_resolution: int = Field(64, ge=16, le=256, description="voxels per side of the carving volume")
    silhouette_threshold: float = Field(25.0, gt=0, le=255,
                                        description="max-channel difference to the plate that counts as object")
    morphology_px: int = Field(3, ge=1, le=15, description="kernel of the open/close clean-up, pixels")
    carve_tolerance: int = Field(1, ge=0, le=100, description="carving keeps a voxel outside at most this "
                                                              "many silhouettes (0: inside all of them, the old "
                                                              "rule; see docs/pipeline.md)")
    silhouette_method: Literal["noise", "threshold"] = Field(
        "noise", description="'noise': colour distance to the plate in units of the camera noise measured on "
                             "the plates, with hysteresis (finds dark parts before a backdrop of their own "
                             "grey); 'threshold': max-channel difference > silhouette_threshold (the old "
                             "method; see docs/pipeline.md)")
    silhouette_low_sigma: float = Field(4.0, gt=0, le=100, description="'noise': a pixel this many σ from "
                                                                       "the plate is a candidate")
    silhouette_high_sigma: float = Field(8.0, gt=0, le=200, description="'noise': a candidate region is kept "
                                                                        "when a pixel in it is this many σ off")
    silhouette_refine: Literal["alpha", "grabcut", "none"] = Field(
        "alpha", description="'noise': border refinement: 'alpha' keeps a border pixel when it is at least "
                             "half object by its colour, 'grabcut' re-labels the border band with OpenCV's "
                             "GrabCut (slower), 'none'")
    refine_silhouettes: bool = Field(True, description="refine the ICP result so the mesh reprojects onto "
                                                       "the silhouettes")
    min_alignment_iou: float = Field(0.6, ge=0, le=1, description="fail the job below this reprojection IoU")
    clamp: float | None = Field(80.0, gt=0, description="residual clamp |r| ≤ clamp, 8-bit units at unit "
                                                     "irradiance (null: no clamp; see docs/pipeline.md)")
    pca_tolerance: float = Field(0.01, gt=0, lt=1, description="PCA error below this fraction of the signal")
    pca_error: Literal["energy", "rms"] = Field(
        "energy", description="energy: squared PCA error ≤ tolerance × signal energy; rms: ‖error‖ ≤ "
                              "tolerance × ‖signal‖ (stricter)")
    ks_per: Literal["texel", "patch"] = Field(
        "patch", description="Phong's specular coefficient per texel, or one per patch shared by its texels "
                             "(pools the few samples that see a sharp highlight; see docs/pipeline.md)")
    kd_support: float = Field(
        0.25, ge=0, le=10, description="a texel whose diffuse regressor was seen with less than this Σ (n·l·D)² "
                                      "(in head-on samples: 0.25 is one at n·l = ½; grazing views only) takes "
                                      "its kd partly from its patch's typical kd (ridge prior; 0: off)")
    refit_without_outliers: bool = Field(
        False, description="refit Phong without the entries whose residual exceeds the clamp (drops the "
                           "peaks of sharp highlights along with the outliers; off by default)")
    normal_smoothing_mm: float = Field(
        3.0, ge=0, le=50, description="texel normals: vertex normals diffused over the mesh to about this "
                                      "radius, past the scan's noise (0: none). 3 mm is best of 0/3/5 on the "
                                      "simulated can and can-ggx (+1.3 / +0.2 dB undeformed; docs/pipeline.md)")
    pack: bool = Field(
        True, description="store what a renderer reads quantised and compressed (3–4 bit levels with per-patch "
                          "scales, zstd; the mesh exact, geometry that can be derived from it not stored): about "
                          "20:1 against the object's captured pixels at paper scale and 200:1 at 1,080 frames of "
                          "640×480, within 0.25 dB (docs/stores.md); false: float32 arrays as fitted")
    max_rank: int = Field(24, ge=1, le=256, description="K: eigen-textures kept at most per patch")
    lobes: list[Literal[FAMILY_NAMES]] = Field(  # the lobe families of lightdome.core.reflectance
        default_factory=lambda: list(FAMILY_NAMES), min_length=1, max_length=len(FAMILY_NAMES),
        description="candidate specular lobes, one chosen per patch by least squares: 'phong' (max(r·v,0)^p, "
                    "the paper's), 'aniso' (half-vector lobes 4× sharper across the patch's t or b axis, "
                    "for fibres, weaves and brushed metal) and 'ggx' (microfacet GGX lobes of width α, "
                    "without and with Schlick's Fresnel, for rough plastics and metals; clipped samples as lower "
                    "bounds; +2 dB on can-ggx under Mitsuba, neutral on the can); ['phong'] is the paper's model")
    exponents: list[float] = Field(default_factory=lambda: [1, 2, 4, 8, 16, 32, 64, 128],
                                   min_length=1, description="candidate Phong exponents (one chosen per patch)")
    diffuse: list[Literal[DIFFUSE_MODELS]] = Field(  # the diffuse models of lightdome.core.reflectance
        default_factory=lambda: list(DIFFUSE_MODELS), min_length=1, max_length=len(DIFFUSE_MODELS),
        description="candidate diffuse models, one chosen per patch by least squares like the exponent: "
                    "'lambert' (kd·n·l, the paper's Phong) and 'coupled' (Ashikhmin–Shirley's coupled "
                    "diffuse, darker towards grazing light and view, as under a glossy coat); "
                    "['lambert'] is the paper's model (see docs/pipeline.md)")
    fill_unseen: bool = Field(True, description="texels no valid sample observed (under the platform) take "
                                                "kd and ks from the nearest observed texels with a similar "
                                                "normal, zero residual; recorded in samples/texel_filled "
                                                "(false: they stay black; see docs/pipeline.md)")
    fill_normal_deg: float = Field(30.0, gt=0, le=180, description="fill_unseen: neighbours whose normal is "
                                                                   "within this angle of the texel's")
    min_texel_fraction: float = Field(0.5, gt=0, le=1,
                                      description="a patch's sample is valid when this fraction of its texels "
                                                  "was observed")
    grazing_deg: float = Field(80.0, gt=0, le=90, description="exclude samples with view or light beyond this")
    saturation: int = Field(254, ge=1, le=255, description="a sample with any channel ≥ this is clipped")
    saturated: Literal["keep", "exclude"] = Field(
        "keep", description="clipped samples: 'keep' fits them at their clipped value (the brightest "
                            "part of a highlight), 'exclude' drops them (see docs/pipeline.md)")
    seed: int = Field(0, description="seed of the patch clustering (the store is deterministic given it)")
    truth_frames: int = Field(6, ge=0, le=1000, description="frames scored against the simulator's true "
                                                            "silhouettes (simulated captures only)")
    fault_delay_s: float = Field(0.0, ge=0, le=60, description="sleep this long in every block task "
                                                               "(fault drills: time to kill a worker mid-chord)")

    @field_validator("exponents")
    @classmethod
    def _positive(cls, v: list[float]) -> list[float]:
        if any(x <= 0 for x in v):
            raise ValueError("Phong exponents must be positive")
        return v


class JobRequest(BaseModel):
    """Submit a job: a capture store and a range scan become a BTF store (the scan: a file, or the one the
    capture session took, kept in the capture store)."""

    model_config = ConfigDict(extra="forbid")
    capture: str = Field(..., min_length=1, description="capture store URL or path (opened read-only)")
    scan: str | None = Field(None, min_length=1, description="range scan mesh (PLY) as a path or URL (its "
                             "truth JSON may sit beside it); null (the default): the capture's own range "
                             "scan, the one its session took (array scan_ply of the capture store; 400 where "
                             "the capture holds none), its truth in the capture's attribute scan_truth")
    out: str = Field(..., min_length=1, description="BTF store to write: an absolute path inside the job "
                     "API's objects folder (or an object-storage URL). The job writes <out>.partial-<job> "
                     "and renames it to out only when it succeeded")
    replace: bool = Field(False, description="replace the BTF store already at out (without it such a job "
                                             "is refused with 409); the old store stays until the new one "
                                             "is complete. A capture store is never replaced")
    params: PipelineParams = Field(default_factory=PipelineParams)

    @field_validator("capture", "scan", "out")
    @classmethod
    def _no_control_characters(cls, v: str | None) -> str | None:
        if v is not None and any(ord(ch) < 32 or ord(ch) == 127 for ch in v):  # a NUL byte fails deep in os/zarr calls
            raise ValueError("paths and URLs must not contain NUL or other control characters")
        return v


class JobStatus(BaseModel):
    """One-call status of a job."""

    id: str
    state: JobState
    stage: str | None = Field(None, description="stage running now (or the last one)")
    percent: float = Field(0.0, ge=0, le=100)
    eta_s: float | None = Field(None, description="estimated seconds left")
    error: str | None = None
    blocks_done: int = 0
    n_blocks: int = 0
    created: float
    started: float | None = None
    finished: float | None = None
    request: JobRequest
    attempt: int = Field(1, description="1 + number of retries")


class JobEvent(BaseModel):
    """A progress event, as streamed over SSE (event name = ``kind``)."""

    seq: int
    job: str
    kind: Literal["state", "stage", "block", "error"]
    stage: str | None = None
    block: int | None = None
    percent: float = 0.0
    message: str = ""
    time: float


class JobList(BaseModel):
    jobs: list[JobStatus]
