"""Typed configs for the model and training, and the named presets.

Presets: ``tiny`` (tests, seconds), ``small`` (2 CPU cores, <= 30 min on 100 demos, horizon 4),
``small-h16`` (horizon 16, n_obs 8: the frequency mask and DMD windows really work), ``paper``
(the paper's scale, ~224M parameters). A preset name may carry a method suffix:
``small:fm``, ``small:cfm``, ``small:mlp_readout``.

Where the paper is silent the value is ours (marked "ours" below; docs/model.md lists these choices).
"""

from __future__ import annotations

from koopmanflow import KoopmanflowError

import dataclasses
from dataclasses import dataclass, field, fields, asdict
from typing import Any, Literal

Method = Literal["koopmanflow", "fm", "cfm", "mlp_readout"]
METHODS: tuple[str, ...] = ("koopmanflow", "fm", "cfm", "mlp_readout")
DMD_STEPS: tuple[str, ...] = ("onestep", "advance", "identity", "forecast")


class ConfigError(KoopmanflowError, ValueError):
    """A config value is out of range or names something unknown."""


@dataclass
class ModelConfig:
    """Architecture of the KoopmanFlow network (paper Sec. 3.1-3.2)."""

    method: str = "koopmanflow"
    """koopmanflow (HKFFN + fused co-training) | fm (monolithic flow matching, NFE 10) |
    cfm (consistency flow training without HKFFN, ManiFlow-like) | mlp_readout (HKFFN -> MLP ablation)."""
    horizon: int = 4
    """T: action steps per chunk (paper C.3: 4 for Adroit/DexArt/MetaWorld, 16 for RoboTwin)."""
    n_obs_steps: int = 2
    """observation history length (paper C.3: 2, or 8 with horizon 16)."""
    n_action_steps: int = 3
    """steps executed before replanning (paper C.3: 3 of 4, 12 of 16)."""
    d_model: int = 128
    """D: width of the action tokens in the DiT."""
    n_layers: int = 2
    n_heads: int = 4
    mlp_ratio: float = 4.0
    state_hidden: int = 128
    pc_hidden: tuple[int, ...] = (32, 64)
    """per-point MLP widths of the DP3-style point-cloud encoder (each Linear-LayerNorm-ReLU)."""
    pc_num_tokens: int = 32
    """point tokens kept per observation step for cross-attention (ours: a strided subset, for CPU cost)."""
    image_channels: tuple[int, ...] = (16, 32, 64)
    lang_dim: int = 0
    """size of an optional language embedding vector given with the observation (0: none)."""
    fourier_dim: int = 32
    """Gaussian-Fourier features of the event variable (ours: the consistency step dt)."""
    fourier_scale: float = 4.0
    # Hybrid Koopman FFN (Sec. 3.1-3.2)
    hkffn_blocks: str = "last"
    """last: one terminal HKFFN (default) | all: HKFFN also replaces the FFN of every DiT block."""
    alpha: float = 0.85
    """cumulative spectral energy kept in X_inv (paper: plateau 0.80-0.90; ours 0.85)."""
    spectrum_momentum: float = 0.99
    """EMA momentum of the dataset-averaged amplitude spectrum of h_in (ours)."""
    koopman_dim: int = 64
    """lifted dimension of the invariant branch (E_inv output, K_inv is koopman_dim^2)."""
    dynamic_dim: int = 128
    """d: lifted dimension of the variant branch where localized DMD runs (paper: 128)."""
    dmd_lambda: float = 1e-3
    """Tikhonov damping lambda of K_loc (paper B.1: 1e-3)."""
    dmd_solver: str = "gram"
    """gram: K_loc = Y (X^T X + lambda I)^-1 X^T | svd: thin SVD with filter factors s/(s^2+lambda)."""
    dmd_step: str = "onestep"
    """onestep: h_var[tau] from K_loc Z_{tau-1} (DMD one-step reconstruction) | advance: K_loc Z_tau |
    identity: no DMD, K_loc = I (the ablation) | forecast (ours): the trailing window's K_loc applied to
    its own last state, a real one-step prediction (see dmd.localized_dmd)."""
    dmd_rank: int = 0
    """ours (the paper's "Truncated SVD"): r > 0 cuts K_loc's pseudo-inverse to the top r singular
    directions of each window, so that it is a rank-r filter even inside the window; it must be
    below m = tau_w - 1 to cut anything. 0: no cut (the paper's damped least squares)."""
    dmd_max_radius: float = 1.0
    """ours: spectral radius K_loc is clamped to under ``forecast`` or a rank cut (<= 0: no clamp)."""
    min_variant_bins: int = 0
    """ours: the top k frequency bins always go to the variant branch, whatever alpha keeps (0: the
    paper's alpha rule alone). At T = 4 the bins are DC, k = 1 and Nyquist; 1 gives X_var the Nyquist
    bin at least, 2 bins 1 and 2 (docs/model.md: what the frozen mask means at T = 4)."""
    tau_w: int = 0
    """DMD window length; 0 means the paper's max(4, T // 4)."""
    koopman_recon: bool = False
    """add the optional Koopman reconstruction loss (introduction; off by default)."""
    rtc_max_delay: int = 0
    """training-time real-time chunking (arXiv 2512.05964; ours for this model): K > 0 trains with a delay
    d ~ U{0..K} per sample, the chunk's true first d actions given as a prefix at flow time 1 (marked by a
    learned token embedding) and no loss on them, so that at inference a chunk continues the prefix a
    client commits (protocol 2 ``prefix``). 0: off, the model takes no prefix."""

    def validate(self) -> "ModelConfig":
        if self.method not in METHODS:
            raise ConfigError(f"method {self.method!r} is unknown; expected one of {METHODS}")
        if self.hkffn_blocks not in ("last", "all"):
            raise ConfigError(f"hkffn_blocks must be 'last' or 'all', got {self.hkffn_blocks!r}")
        if self.dmd_solver not in ("gram", "svd"):
            raise ConfigError(f"dmd_solver must be 'gram' or 'svd', got {self.dmd_solver!r}")
        if self.dmd_step not in DMD_STEPS:
            raise ConfigError(f"dmd_step must be one of {', '.join(DMD_STEPS)}, got {self.dmd_step!r}")
        if self.dmd_rank < 0 or (self.dmd_rank and self.dmd_rank >= self.window - 1):
            raise ConfigError(f"dmd_rank must be 0 (no cut) or 1..{self.window - 2} (below m = tau_w - 1 = "
                              f"{self.window - 1} pairs in a window), got {self.dmd_rank}")
        if not 0 <= self.rtc_max_delay < self.horizon:
            raise ConfigError(f"rtc_max_delay must be in [0, horizon={self.horizon}) (a prefix leaves at least one "
                              f"action to predict), got {self.rtc_max_delay}")
        if not 0 <= self.min_variant_bins <= self.horizon // 2:
            raise ConfigError(f"min_variant_bins must be in [0, {self.horizon // 2}] (horizon {self.horizon} has "
                              f"{self.horizon // 2 + 1} frequency bins and DC stays kept), got {self.min_variant_bins}")
        if not 0.0 < self.alpha <= 1.0:
            raise ConfigError(f"alpha must be in (0, 1], got {self.alpha}")
        if self.horizon < 2:
            raise ConfigError(f"horizon must be >= 2 (DMD needs two steps), got {self.horizon}")
        if not 1 <= self.n_action_steps <= self.horizon:
            raise ConfigError(f"n_action_steps must be in [1, horizon={self.horizon}], got {self.n_action_steps}")
        if self.n_obs_steps < 1:
            raise ConfigError(f"n_obs_steps must be >= 1, got {self.n_obs_steps}")
        if self.d_model % self.n_heads or (self.d_model // self.n_heads) % 2:
            raise ConfigError(f"d_model={self.d_model} must split into n_heads={self.n_heads} heads of even size (RoPE)")
        return self

    @property
    def has_hkffn(self) -> bool:
        return self.method == "koopmanflow"

    @property
    def window(self) -> int:
        """tau_w = max(4, T // 4) (Sec. 3.2), capped at T (ours: T < tau_w uses one window of all T steps)."""
        w = self.tau_w if self.tau_w > 0 else max(4, self.horizon // 4)
        return min(w, self.horizon)


@dataclass
class TrainConfig:
    """Fused co-training (Sec. 3.3, Algorithm E.1) and the optimiser."""

    batch_size: int = 64
    steps: int = 1000
    lr: float = 3e-4
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    grad_clip: float = 1.0
    r_ct: float = 0.2
    """consistency batch ratio r_ct (paper: 0.2; ManiFlow: 0.25)."""
    lambda_dec: float = 0.5
    """lambda_dec weighting L_decoupled (paper: 0.5)."""
    lambda_temporal: float = 0.01
    """L_temp_diff and L_change_rate weight (appendix B gives none; ours 0.01, chosen on held-out
    NFE-1 MSE: 0.1 doubled it, results/experiments/diag_koopmanflow_fit.json)."""
    lambda_spatial: float = 0.01
    """L_spatial weight (appendix B gives none; ours 0.01)."""
    lambda_recon: float = 0.1
    """weight of the optional Koopman reconstruction loss (ours)."""
    use_ct: bool = True
    use_decoupled: bool = True
    dec_terms: tuple[str, ...] = ("ct_inv", "inv_cross", "var_flow")
    """the terms of L_decoupled that are on (all three: Eq. 8; fewer: the per-term ablation)."""
    use_reg: bool = True
    fm_t_dist: str = "uniform"
    """t for the FM part: uniform (paper Alg. E.1) | beta (ManiFlow: Beta(1, 1.5) * 0.999)."""
    teacher_dt: str = "zero"
    """event variable the EMA teacher sees in the CT target and L_decoupled / L_reg: same (the student's dt) |
    zero (the instantaneous flow field, dt = 0; the paper writes v_ema(X_t', t') without dt)."""
    anchor_dt: str = "zero"
    """event variable of the EMA teacher in L_CT_inv and L_var_flow, the terms at the student's own point
    (X_t, t): zero (as ``teacher_dt``) | same (the student's dt: the teacher's own jump, an EMA anchor)."""
    cross_at_end: str = "skip"
    """skip: L_inv_cross, L_temp_diff and L_change_rate leave out the CT samples with t' = 1, where the
    teacher's velocity E[X_1 - X_0 | X_1] = X_1 is not the flow's X_1 - X_0 (ours) | keep: all samples."""
    cross_step: float = 0.0
    """Delta t of L_inv_cross, L_temp_diff and L_change_rate (the terms against the teacher at a later
    flow time; the paper: "consecutive diffusion steps", without a distribution): 0 uses the CT
    sample's own dt ~ U(0, 1) | s > 0: one step t + s (ours). The raw teacher velocity at t' carries
    the teacher's error in X_1 times 1 / (1 - t'), which the CT target cancels by its factor (1 - t')
    and these terms do not."""
    teacher: str = "ema"
    """the network behind the CT target, L_decoupled and L_reg: ema (the paper's v_ema, the EMA weights
    the checkpoint also stores) | online (the student's own current weights without gradient, as
    improved consistency training uses: no lag behind the student; the checkpoint is still the EMA)."""
    ema_max_decay: float = 0.9999
    ema_power: float = 0.75
    """EMA decay = min(ema_max_decay, 1 - (1 + step)^-ema_power) (ManiFlow's schedule)."""
    mask_warmup_steps: int = -1
    """steps during which the HKFFN frequency mask follows the spectrum EMA, then frozen (ours);
    -1: 10% of the steps."""
    val_fraction: float = 0.05
    """fraction of episodes held out for validation (at least one when there are >= 2)."""
    log_every: int = 20
    ckpt_every: int = 200
    seed: int = 0
    num_threads: int = 2
    state_noise: float = 0.0
    """std of Gaussian noise added to the normalised ``agent_pos`` of every training sample (ours; 0: none).
    Against a policy that continues its own past motion (read from the state history) instead of reading
    the scene: with the fine detail of the state blurred, the point cloud is what tells demos apart."""
    rtc_prefix_noise: float = 0.0
    """with ``model.rtc_max_delay``: std of Gaussian noise on the committed prefix the model is shown in
    training (normalised action units; ours, 0: the demonstration's own actions). On a robot the
    prefix is a chunk planned steps earlier, error included; a policy shown only true prefixes leaned
    on them (experiments/README.md), as one shown an exact state history copied it."""
    shift_aug: float = 0.0
    """half-width [m] of a uniform random shift of the whole scene in x and y per training sample (ours;
    0: none): the point cloud, and the state and action dimensions that are positions in the world,
    move together (the dataset's translation spec, written by kf-collect from the env's
    ``translation_spec()``). With few demonstrations the policy sees few object positions; the shift
    shows it that its targets move with the scene."""
    shortcuts: bool = True
    """exact rearrangements of the training step (the same values and gradients up to float rounding):
    selected-point backward in the point-cloud encoder, value-last cross-attention, the teacher's two
    evaluations in one batched call, fused AdamW; the model's own are ``Shortcuts.training`` (the student)
    and ``Shortcuts.teacher`` (the EMA teacher), policy/shortcuts.py. false: the plain computation (for checking)."""
    compile: bool | str = False
    """torch.compile the encoders and the velocity field of the student and the EMA teacher for the
    training step (validation and checkpoints stay eager). true | false | auto (`small`): compile when
    the run's steps pay for it, from COMPILE_AUTO_STEPS["cold"] (3000) steps with an empty compile
    cache and ["warm"] (500) with a warm one, divided by the step's size against `small`'s
    (train.step_cost: 16x for small-h16) (kf-train's own cache; measured: results/bench/compile_cache.json,
    results/bench/train.json). A compile happens at start and once more when the frequency mask
    freezes. Where the compiler fails, training goes on eagerly with a warning."""
    precision: str = "fp32"
    """fp32 | bf16 (ours). bf16: the student's and the teacher's forward passes in the training step run
    under torch.autocast to bfloat16 (matrix products in bfloat16, reductions and losses in float32);
    weights, gradients, the optimiser, the EMA, validation and checkpoints stay float32, and the DMD's
    small solves stay float64 (policy/dmd.py). For CPUs with AVX512-BF16 or AMX and for CUDA; on this
    project's 2-core EPYC the compiled `small` step ran 1.56x faster (results/bench/train_bf16.json)."""

    def validate(self) -> "TrainConfig":
        if not 0.0 <= self.r_ct < 1.0:
            raise ConfigError(f"r_ct must be in [0, 1), got {self.r_ct}")
        if self.teacher_dt not in ("same", "zero"):
            raise ConfigError(f"teacher_dt must be 'same' or 'zero', got {self.teacher_dt!r}")
        if self.anchor_dt not in ("same", "zero"):
            raise ConfigError(f"anchor_dt must be 'same' or 'zero', got {self.anchor_dt!r}")
        if self.teacher not in ("ema", "online"):
            raise ConfigError(f"teacher must be 'ema' or 'online', got {self.teacher!r}")
        if self.cross_at_end not in ("skip", "keep"):
            raise ConfigError(f"cross_at_end must be 'skip' or 'keep', got {self.cross_at_end!r}")
        if not set(self.dec_terms) <= {"ct_inv", "inv_cross", "var_flow"}:
            raise ConfigError(f"dec_terms must be among ct_inv, inv_cross, var_flow, got {self.dec_terms!r}")
        if not 0.0 <= self.cross_step < 1.0:
            raise ConfigError(f"cross_step must be in [0, 1), got {self.cross_step}")
        if self.fm_t_dist not in ("uniform", "beta"):
            raise ConfigError(f"fm_t_dist must be 'uniform' or 'beta', got {self.fm_t_dist!r}")
        if self.state_noise < 0:
            raise ConfigError(f"state_noise must be >= 0, got {self.state_noise}")
        if self.rtc_prefix_noise < 0:
            raise ConfigError(f"rtc_prefix_noise must be >= 0, got {self.rtc_prefix_noise}")
        if self.shift_aug < 0:
            raise ConfigError(f"shift_aug must be >= 0 (metres), got {self.shift_aug}")
        if self.precision not in ("fp32", "bf16"):
            raise ConfigError(f"precision must be 'fp32' or 'bf16', got {self.precision!r}")
        if self.batch_size < 2:
            raise ConfigError(f"batch_size must be >= 2, got {self.batch_size}")
        if self.compile not in (True, False, "auto"):
            raise ConfigError(f"compile must be true, false or auto, got {self.compile!r}")
        return self


COMPILE_AUTO_STEPS = {"cold": 3000, "warm": 500}
"""train.compile=auto compiles from this many steps: a compile costs ~190-210 s cold and ~30 s warm on
2 cores, and saves ~0.062 s of the ~0.22 s eager step of `small` at batch 128 (results/bench/compile_cache.json)."""


@dataclass
class Preset:
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    default_nfe: int = 1


def _preset(name: str) -> Preset:
    if name == "tiny":
        return Preset(
            ModelConfig(d_model=64, n_layers=2, n_heads=4, state_hidden=64, pc_hidden=(16, 32), pc_num_tokens=8,
                        image_channels=(8, 16, 16), fourier_dim=16, koopman_dim=64, dynamic_dim=64),
            TrainConfig(batch_size=64, steps=400, lr=2e-3, warmup_steps=20, ckpt_every=200),
        )
    if name == "small":
        return Preset(
            ModelConfig(d_model=128, n_layers=4, n_heads=4, state_hidden=128, pc_hidden=(32, 64), pc_num_tokens=32,
                        koopman_dim=128, dynamic_dim=128),
            # L_decoupled off at this budget (ours, chosen on held-out NFE-1 MSE: on the laptop demos at
            # 2000 x 128 it doubles it, 0.00092 against 0.00042, and each of its terms alone costs as
            # much; results/experiments/diag_fit_gap.json); ``--set train.use_decoupled=true`` for the paper's
            # lambda_dec = 0.5, which the ``paper`` preset keeps
            TrainConfig(batch_size=128, steps=2500, lr=5e-4, warmup_steps=100, ckpt_every=250, compile="auto",
                        use_decoupled=False),
        )
    if name == "small-h16":
        p = _preset("small")
        p.model.horizon, p.model.n_obs_steps, p.model.n_action_steps = 16, 8, 12
        return p
    if name == "paper":
        # Sized to the paper's ~224M parameters: 8 DiT blocks (the bimanual runs put HKFFN in all 8).
        return Preset(
            ModelConfig(d_model=1024, n_layers=8, n_heads=16, state_hidden=512, pc_hidden=(64, 128, 256, 512),
                        pc_num_tokens=128, image_channels=(32, 64, 128, 256), fourier_dim=256,
                        koopman_dim=512, dynamic_dim=128),
            TrainConfig(batch_size=256, steps=200_000, lr=1e-4, warmup_steps=1000, ckpt_every=5000),
        )
    raise ConfigError(f"unknown config {name!r}; expected one of tiny, small, small-h16, paper "
                      "(optionally with a method suffix, e.g. small:fm)")


PRESETS: tuple[str, ...] = ("tiny", "small", "small-h16", "paper")


def get_preset(name: str) -> Preset:
    """``tiny`` / ``small`` / ``small-h16`` / ``paper``, optionally ``<name>:<method>``."""
    base, _, method = name.partition(":")
    p = _preset(base)
    if method:
        p.model.method = method
    if p.model.method == "fm":
        p.default_nfe = 10  # monolithic flow matching is sampled with 10 Euler steps
        p.train.r_ct = 0.0
        p.train.use_ct = False
    if not p.model.has_hkffn:
        p.train.use_decoupled = False
        p.train.use_reg = False
    p.model.validate()
    p.train.validate()
    return p


def _from_dict(cls, d: dict[str, Any]):
    names = {f.name: f for f in fields(cls)}
    unknown = sorted(set(d) - set(names))
    if unknown:
        raise ConfigError(f"{cls.__name__} has no field(s) {unknown}; known: {sorted(names)}")
    kw = {}
    for k, v in d.items():
        kw[k] = tuple(v) if isinstance(v, list) else v
    return cls(**kw)


def model_config_from_dict(d: dict[str, Any]) -> ModelConfig:
    return _from_dict(ModelConfig, d).validate()


def train_config_from_dict(d: dict[str, Any]) -> TrainConfig:
    return _from_dict(TrainConfig, d).validate()


def to_dict(cfg) -> dict[str, Any]:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()}


def override(cfg, **kw):
    """A copy of a config dataclass with some fields replaced (unknown names are an error)."""
    names = {f.name for f in fields(cfg)}
    bad = sorted(set(kw) - names)
    if bad:
        raise ConfigError(f"{type(cfg).__name__} has no field(s) {bad}")
    return dataclasses.replace(cfg, **kw)


# ---------------------------------------------------------------------------------------------- experiments
@dataclass(frozen=True)
class Experiment:
    """A named training recipe (``kf-train --experiment NAME``): a preset, its overrides, its budget,
    and the demonstrations it expects (the kf-collect command that makes them). What a results file
    or a script names instead of a string of ``--set`` flags."""

    name: str
    config: str
    sets: tuple[str, ...] = ()
    steps: int | None = None
    data: str = ""
    doc: str = ""


_T4 = ("model.alpha=0.8", "train.compile=true")  # at T = 4 the mask needs alpha 0.8 to leave the variant branch a
# bin (docs/model.md); the recipes compiled, as they ran (train.compile=auto would decide by the steps)
_DEXART = (*_T4, "train.state_noise=0.15")  # dexart's absolute base targets (docs/training.md)
_DEXART_DATA = "kf-collect --env {task} --episodes 100 --out data/{task}.zarr --seed 1000"
_MW_DATA = "kf-collect --env {task} --episodes 10 --out data/{short}.zarr --seed 1000"


def _experiments() -> dict[str, Experiment]:
    out = [Experiment("dexart-bucket-small", "small", (*_DEXART, "train.num_threads=1"), 8000,
                      "kf-collect --env dexart-bucket --episodes 100 --out data/dexart-bucket-wide.zarr --seed 1000",
                      "the bundled checkpoint (checkpoints/dexart-bucket-small), 95 train / 5 held-out episodes")]
    methods = {"koopmanflow": "small", "cfm": "small:cfm", "fm": "small:fm"}
    for m, cfg in methods.items():
        out.append(Experiment(f"ladder-metaworld-{m}", cfg, (*_T4, "train.num_threads=1"), 1500, _MW_DATA,
                              "the ladder's MetaWorld cell (experiments/ladder.sh)"))
        out.append(Experiment(f"ladder-dexart-{m}", cfg, (*_DEXART, "train.num_threads=1"), 4000, _DEXART_DATA,
                              "the ladder's dexart cell (experiments/ladder.sh)"))
    claim = {"koopmanflow": ("small", ()), "cfm": ("small:cfm", ()), "mlp_readout": ("small:mlp_readout", ()),
             "dmd_identity": ("small", ("model.dmd_step=identity",))}
    for m, (cfg, extra) in claim.items():
        out.append(Experiment(f"bucket-claim-{m}", cfg, (*_DEXART, "train.num_threads=1", *extra), 4000,
                              _DEXART_DATA.format(task="dexart-bucket"),
                              "the pre-registered dexart-bucket test (experiments/bucket_claim.sh, docs/benchmarks.md)"))
    ablations = {"full": ("small", ()), "dec": ("small", ("train.use_decoupled=true", "train.lambda_dec=0.5")),
                 "mlp_readout": ("small:mlp_readout", ()), "no_reg": ("small", ("train.use_reg=false",)),
                 "no_ct": ("small", ("train.use_ct=false",)), "dmd_advance": ("small", ("model.dmd_step=advance",)),
                 "dmd_identity": ("small", ("model.dmd_step=identity",))}
    for v, (cfg, extra) in ablations.items():
        out.append(Experiment(f"ablation-{v}", cfg, (*_T4, *extra), None, "",
                              "an ablation of experiments/ablations.sh (the task's ladder budget: --steps)"))
        out.append(Experiment(f"ablation-dexart-{v}", cfg, (*_DEXART, *extra), None, "",
                              "an ablation of experiments/ablations.sh on a dexart task (the ladder budget: --steps)"))
    # T = 16, 8 executed (issue-tracked recipe: the paper's horizon for RoboTwin, 8 of 16 executed so that
    # delays up to 8 steps leave every chunk its part): the readouts that make K_loc predict, against cfm
    h16 = {"koopmanflow": ("small-h16", ()), "forecast": ("small-h16", ("model.dmd_step=forecast",)),
           "rank2": ("small-h16", ("model.dmd_rank=2",)), "cfm": ("small-h16:cfm", ())}
    for v, (cfg, extra) in h16.items():
        for task, data, sets in (("dexart-bucket", _DEXART_DATA.format(task="dexart-bucket"), ("train.state_noise=0.15",)),
                                 ("metaworld-hammer", _MW_DATA.format(task="metaworld-hammer", short="hammer"), ()),
                                 ("metaworld-dial-turn", _MW_DATA.format(task="metaworld-dial-turn", short="dial-turn"), ())):
            steps = 4000 if task.startswith("dexart") else 1500
            # compiled: an eager T = 16 step (8 observation frames of 512 points) took > 3 s here, so even a
            # 1500-step run pays for the compile (train.compile=auto judges by `small`'s step)
            out.append(Experiment(f"h16-{task}-{v}", cfg, ("model.n_action_steps=8", "train.num_threads=1",
                                                           "train.compile=true", *sets, *extra),
                                  steps, data, "the T = 16 table (docs/benchmarks.md)"))
            if v == "koopmanflow":  # the latency sweep's rtc cells at T = 16: prefixes up to half the executed 8
                out.append(Experiment(f"h16-{task}-rtc", cfg, ("model.n_action_steps=8", "train.num_threads=1",
                                                               "train.compile=true", *sets, "model.rtc_max_delay=4",
                                                               "train.rtc_prefix_noise=0.05"),
                                      steps, data,
                                      "T = 16 trained for real-time chunking (prefixes up to 4 of 8 executed, noisy as in "
                                      "bucket-rtc-noise): the latency sweep"))
    out.append(Experiment("rtc-metaworld", "small", (*_T4, "train.num_threads=1", "model.rtc_max_delay=2"), 1500,
                          _MW_DATA.format(task="metaworld-<task>", short="<task>"),
                          "a MetaWorld task trained for real-time chunking (prefixes up to 2 of 4 steps): the latency sweep"))
    out.append(Experiment("rtc-noise-metaworld", "small", (*_T4, "train.num_threads=1", "model.rtc_max_delay=2",
                                                           "train.rtc_prefix_noise=0.05"), 1500,
                          _MW_DATA.format(task="metaworld-<task>", short="<task>"),
                          "rtc-metaworld with noise on the prefix in training (std 0.05, as bucket-rtc-noise)"))
    out.append(Experiment("bucket-rtc", "small", (*_DEXART, "train.num_threads=1", "model.rtc_max_delay=2"), 4000,
                          _DEXART_DATA.format(task="dexart-bucket"),
                          "dexart-bucket trained for real-time chunking (prefixes up to 2 of 4 steps): the latency sweep's rtc cells"))
    out.append(Experiment("bucket-rtc-noise", "small", (*_DEXART, "train.num_threads=1", "model.rtc_max_delay=2",
                                                        "train.rtc_prefix_noise=0.05"), 4000,
                          _DEXART_DATA.format(task="dexart-bucket"),
                          "bucket-rtc with noise on the prefix in training (std 0.05, about twice the policy's own "
                          "one-step error): does RTC keep the lift when the prefix is not exact"))
    return {e.name: e for e in out}


EXPERIMENTS: dict[str, Experiment] = _experiments()


def get_experiment(name: str) -> Experiment:
    if name not in EXPERIMENTS:
        raise ConfigError(f"unknown experiment {name!r}; expected one of {sorted(EXPERIMENTS)}")
    return EXPERIMENTS[name]
