"""Configuration of the StyleSpeaker network (``docs/model.md``).

    cfg = ModelConfig.from_dict(json.load(f))      # unknown keys → ConfigError
    json.dump(cfg.to_dict(), f)

Every field has a default so that a config file only names what it changes. The defaults are
the small model meant for the shipped checkpoint (mel audio encoder, about 0.9 M parameters
for V = 468); ``docs/model.md`` gives the reasons for each choice the paper leaves open.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from typing import Any, TypeVar

from stylespeaker.common.errors import InputError

AUDIO_KINDS = ("mel", "wavlm", "whisper")
FEEDBACK_KINDS = ("none", "motion")
INFUSION_KINDS = ("primitives", "additive")
STYLE_SOURCES = ("reference", "onehot")


class ConfigError(InputError):
    """A model config that cannot be used (unknown key, wrong type, bad value).

    A subclass of :class:`InputError`, so the CLI prints it as one ``error:`` line.
    """


@dataclass
class AudioEncoderConfig:
    """Audio encoder: ``whisper`` (the default: Whisper tiny.en's frozen encoder in CTranslate2
    + a trainable adapter), ``mel`` (built in, trained from scratch) or ``wavlm``
    (transformers).

    Attributes:
        kind: ``"whisper"`` (default), ``"mel"`` or ``"wavlm"``.
        sample_rate: Hz of the input waveform (16000 for every encoder; ``whisper`` needs it).
        n_fft: STFT size in samples (400 = 25 ms at 16 kHz).
        hop_length: STFT hop in samples (160 = 10 ms → 100 feature frames/s, above any
            motion frame rate in use: 25, 30, 60 fps).
        n_mels: mel bands. f_min, f_max: their range in Hz (f_max None = Nyquist).
        width: channels of the mel network = d_a, the audio feature size it outputs.
        layers: residual dilated-conv blocks of the mel network (dilations 1, 2, 4, ...).
        kernel_size: their kernel (odd).
            ``whisper`` uses width, layers and kernel_size for its adapter; its log-mel is
            Whisper's own (n_fft, hop_length, n_mels, f_min and f_max do not apply).
        wavlm: local directory or hub id for ``WavLMModel.from_pretrained``.
        freeze_feature_encoder: keep WavLM's convolutional feature encoder frozen (the paper).
        normalize_waveform: zero-mean / unit-variance each waveform before WavLM (over its
            valid samples), as WavLM's feature extractor does.
    """

    kind: str = "whisper"
    sample_rate: int = 16000
    n_fft: int = 400
    hop_length: int = 160
    n_mels: int = 80
    f_min: float = 20.0
    f_max: float | None = None
    width: int = 64
    layers: int = 4
    kernel_size: int = 3
    wavlm: str | None = None
    freeze_feature_encoder: bool = True
    normalize_waveform: bool = True


@dataclass
class DecoderConfig:
    """Viseme transformer decoder (FaceFormer-style; ``docs/model.md``).

    Attributes:
        d_model: feature size d_m of the decoder and of the viseme features Z.
        heads: attention heads (d_model must divide by it).
        layers: decoder layers (the paper: "multi-layer"; 2 here).
        ffn: hidden size of each feed-forward block.
        period: frames per period of the periodic positional encoding and of the periodic
            ALiBi bias (30 = one second at 30 fps; use the corpus fps).
        align_window: the alignment mask lets motion frame t attend to audio frames
            t - w … t + w (both at the motion frame rate); 0 = FaceFormer's diagonal.
        dropout: dropout inside the decoder (training only).
        feedback: what the decoder reads as the input of frame t. ``"none"`` (default):
            nothing but the positional encoding, so Z = D_v(A) depends on the audio alone
            (eq. 3) and is style-agnostic by construction; the decoder is still causal (one
            parallel pass, or frame by frame with a KV cache). ``"motion"``: FaceFormer's
            feedback of the previous frame's motion (teacher-forced in training). With ``"motion"``
            teacher forcing hands the decoder the ground truth's own speaking style through
            the past frames, and training learns to ignore the style path (docs/model.md).
        max_len: size hint (frames) for the cached bias table; it grows on demand, so longer
            sequences work — this is not a limit.
    """

    d_model: int = 64
    heads: int = 4
    layers: int = 2
    ffn: int = 128
    period: int = 30
    align_window: int = 1
    dropout: float = 0.1
    feedback: str = "none"
    max_len: int = 600


@dataclass
class StyleConfig:
    """Style encoder, enhancement (eq. 1–2) and style infusion (eq. 4–5).

    Attributes:
        d_s: style vector size (64 ≥ the 36 speakers of the default corpus, so the one-hot
            centre initialisation of L_s needs no projection).
        primitives: e, the number of style primitives (W_i, b_i).
        tcn_layers: residual dilated-conv blocks of each extractor (dilations 1, 2, 4, ...).
        tcn_width: their channels.
        tcn_kernel: their kernel size (odd).
        alpha: α of eq. 2, Ŝ_g = S_r + α·S_bias (paper: 0.1); overridable per call.
        infusion: ``"primitives"`` (the paper's eq. 4–5) or ``"additive"`` — the
            "w/o style primitives" ablation: z^s = z + Linear(Ŝ_g), the style fed directly
            into the features as most earlier methods do.
        centre_motion: remove each vertex's temporal mean from the motion the speaker and
            speaking style extractors read (a style from the dynamics only). Tried to make
            styles of real reconstructions land nearer the training styles; measured worse on
            both the synthetic test sets and the real clips, so off (docs/model.md).
        invariant_offsets: rank of the subspace of *constant* offsets the two motion style
            extractors ignore (0 = none). Training fills the subspace from the face model:
            its identity basis plus the 6 rigid modes (39 for the default face model), the
            directions in which a monocular fit can trade a held expression for the face's
            shape or pose (docs/benchmarks/closed_loop.md). The component of the reference's
            temporal mean in that span is removed, so the split of a video between neutral
            face and motion does not move the style (docs/model.md).
        source: where S_r comes from. ``"reference"`` (the paper): the speaker style
            extractor on a reference motion. ``"onehot"``: FaceFormer's baseline — a learned
            embedding per training speaker (initialised at the one-hot codes); an unseen
            speaker gets the mean training speaker.
        num_speakers: K, the training speakers of ``"onehot"`` (0 otherwise; training fills
            it in from the data, and the network refuses ``"onehot"`` with 0).
    """

    d_s: int = 64
    primitives: int = 16
    tcn_layers: int = 4
    tcn_width: int = 64
    tcn_kernel: int = 5
    alpha: float = 0.1
    infusion: str = "primitives"
    centre_motion: bool = False
    invariant_offsets: int = 0
    source: str = "reference"
    num_speakers: int = 0


@dataclass
class MeshConfig:
    """The animated mesh.

    Attributes:
        num_vertices: V. 468 is the default face model's count; set it from the data (the
            network never assumes a particular V).
        fps: motion frame rate (frames/s); audio features are resampled to it.
        motion_scale: data units per normalised motion unit. The network sees motion / scale
            and outputs displacements in data units; training sets it from the corpus (e.g.
            the std of motion = vertices − template), 1.0 = no normalisation.
    """

    num_vertices: int = 468
    fps: float = 30.0
    motion_scale: float = 1.0


@dataclass
class InferenceConfig:
    """How a checkpoint is run on inputs of any length (the defaults of
    :class:`~stylespeaker.model.inference.InferenceSettings`; α is ``style.alpha``).

    Stored with the checkpoint so that evaluation, animation and every other caller run the
    network the same way; checkpoints written before this section existed get these defaults.

    Attributes:
        window_s: audio longer than this (seconds) is generated in windows of this length:
            the decoder attends over the whole window, so work and memory grow with it.
        overlap_s: consecutive windows share this many seconds, cross-faded linearly.
        reference_frames: the longest style reference fed to the speaker style extractor at
            once (frames); longer references are cut into windows whose S_r are averaged.
    """

    window_s: float = 20.0
    overlap_s: float = 2.0
    reference_frames: int = 1800


@dataclass
class ClosureConfig:
    """Bilabial closure detector (``model/closure.py``): a small head on the audio encoder's
    frozen features that says which frames are /p b m/; at inference the lips are closed to
    ``target_mm`` there with the face model's lip-closing field.

    Attributes:
        enabled: the network has the detector (trained by ``train_closure``).
        threshold: probability above which a frame counts as a bilabial.
        target_mm: inner-lip opening (mm, relative to the template) to close to at a detected
            bilabial (−0.7: the face model's own lip press, as in the synthetic articulation).
        ramp_s: raised-cosine ease in and out around each detected span (seconds).
        hidden: channels of the detector's convolutions. kernel: their width (frames).
    """

    enabled: bool = False
    threshold: float = 0.5
    target_mm: float = -0.7
    ramp_s: float = 0.06
    hidden: int = 64
    kernel: int = 5


@dataclass
class ModelConfig:
    """The whole network: ``audio``, ``decoder``, ``style``, ``mesh`` sections, and how it is
    run at inference (``inference``)."""

    audio: AudioEncoderConfig = field(default_factory=AudioEncoderConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    style: StyleConfig = field(default_factory=StyleConfig)
    mesh: MeshConfig = field(default_factory=MeshConfig)
    inference: InferenceConfig = field(default_factory=InferenceConfig)
    closure: ClosureConfig = field(default_factory=ClosureConfig)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready nested dict of every field (round-trips through :meth:`from_dict`).

        The ``inference`` section is left out while it holds the defaults, so a checkpoint
        trained with default settings keeps the ``config.json`` that earlier versions of the
        toolkit (which do not know the section) can read."""
        d = dataclasses.asdict(self)
        if self.inference == InferenceConfig():
            del d["inference"]
        if self.closure == ClosureConfig():    # likewise: no detector, no section
            del d["closure"]
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "<model config>") -> ModelConfig:
        """Build and validate a config; missing keys take their defaults.

        Args:
            data: nested dict as written by :meth:`to_dict` (or a subset of it).
            source: file name shown in errors.
        Raises:
            ConfigError: an unknown key (named with its section and the known keys), a value
                of the wrong type, or an invalid value.
        """
        cfg = _build(cls, data, "", source)
        cfg.validate(source)
        return cfg

    def validate(self, source: str = "<model config>") -> None:
        """Check values that types cannot express. Raises :class:`ConfigError`."""
        a, d, s, m, inf = self.audio, self.decoder, self.style, self.mesh, self.inference
        checks = [
            (a.kind in AUDIO_KINDS, f"audio.kind must be one of {', '.join(AUDIO_KINDS)}, "
                                    f"not {a.kind!r}"),
            (a.kind != "wavlm" or bool(a.wavlm), "audio.wavlm (a local directory or hub id) "
                                                 "is required when audio.kind is 'wavlm'"),
            (a.kind != "whisper" or a.sample_rate == 16000,
             "audio.sample_rate must be 16000 when audio.kind is 'whisper'"),
            (a.sample_rate > 0 and a.hop_length > 0 and a.n_fft >= a.hop_length,
             "audio needs sample_rate > 0, hop_length > 0 and n_fft >= hop_length"),
            (a.sample_rate / a.hop_length >= m.fps,
             f"audio feature rate {a.sample_rate / a.hop_length:g} Hz is below mesh.fps "
             f"{m.fps:g}; lower audio.hop_length"),
            (a.n_mels > 0 and a.width > 0 and a.layers >= 0, "audio sizes must be positive"),
            (a.kernel_size % 2 == 1, "audio.kernel_size must be odd"),
            (d.d_model > 0 and d.heads > 0 and d.d_model % d.heads == 0,
             f"decoder.d_model ({d.d_model}) must be a positive multiple of decoder.heads "
             f"({d.heads})"),
            (d.layers >= 1 and d.ffn > 0, "decoder.layers and decoder.ffn must be >= 1"),
            (d.period >= 1 and d.align_window >= 0 and d.max_len >= 1,
             "decoder.period >= 1, decoder.align_window >= 0, decoder.max_len >= 1"),
            (0.0 <= d.dropout < 1.0, "decoder.dropout must be in [0, 1)"),
            (d.feedback in FEEDBACK_KINDS, f"decoder.feedback must be one of "
                                           f"{', '.join(FEEDBACK_KINDS)}, not {d.feedback!r}"),
            (s.d_s > 0 and s.primitives >= 1 and s.tcn_layers >= 0 and s.tcn_width > 0,
             "style sizes must be positive (primitives >= 1)"),
            (s.tcn_kernel % 2 == 1, "style.tcn_kernel must be odd"),
            (0 <= s.invariant_offsets <= 3 * m.num_vertices,
             "style.invariant_offsets must be in [0, 3 * mesh.num_vertices]"),
            (s.infusion in INFUSION_KINDS, f"style.infusion must be one of "
                                           f"{', '.join(INFUSION_KINDS)}, not {s.infusion!r}"),
            (s.source in STYLE_SOURCES, f"style.source must be one of "
                                        f"{', '.join(STYLE_SOURCES)}, not {s.source!r}"),
            (s.num_speakers >= 0, "style.num_speakers must be >= 0"),
            (m.num_vertices >= 1 and m.fps > 0 and m.motion_scale > 0,
             "mesh.num_vertices >= 1, mesh.fps > 0 and mesh.motion_scale > 0"),
            (inf.window_s > 0 and 0 <= inf.overlap_s < inf.window_s
             and inf.reference_frames >= 1,
             "inference.window_s > 0, 0 <= inference.overlap_s < inference.window_s and "
             "inference.reference_frames >= 1"),
            (not self.closure.enabled or a.kind == "whisper",
             "closure.enabled needs an audio encoder with a frozen stage (audio.kind "
             "'whisper')"),
            (0.0 < self.closure.threshold < 1.0 and self.closure.ramp_s >= 0
             and self.closure.hidden >= 1 and self.closure.kernel % 2 == 1,
             "closure.threshold in (0, 1), closure.ramp_s >= 0, closure.hidden >= 1 and an "
             "odd closure.kernel"),
        ]
        for ok, problem in checks:
            if not ok:
                raise ConfigError(source, problem)


_T = TypeVar("_T")


def _build(cls: type[_T], data: Any, prefix: str, source: str) -> _T:
    """Instantiate dataclass ``cls`` from ``data``, strictly (no unknown keys, typed values)."""
    where = prefix.rstrip(".") or "config"
    if not isinstance(data, dict):
        raise ConfigError(source, f"{where} must be a mapping, not {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(source, f"unknown key '{prefix}{unknown[0]}' in {where} "
                                  f"(known: {', '.join(sorted(known))})")
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        tp = hints[name]
        if dataclasses.is_dataclass(tp):
            kwargs[name] = _build(tp, value, f"{prefix}{name}.", source)
        else:
            kwargs[name] = _check_type(value, tp, f"{prefix}{name}", source)
    return cls(**kwargs)


def _check_type(value: Any, tp: Any, name: str, source: str) -> Any:
    """Return ``value`` if it fits ``tp`` (int accepted for float); else raise ConfigError."""
    options = typing.get_args(tp) if isinstance(tp, types.UnionType) else (tp,)
    for opt in options:
        if opt is type(None) and value is None:
            return None
        if opt is bool and isinstance(value, bool):
            return value
        if opt is int and isinstance(value, int) and not isinstance(value, bool):
            return value
        if opt is float and isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
        if opt is str and isinstance(value, str):
            return value
        if typing.get_origin(opt) is list and isinstance(value, list):
            (item,) = typing.get_args(opt)
            return [_check_type(v, item, f"{name}[{i}]", source) for i, v in enumerate(value)]
    want = " or ".join("null" if o is type(None) else getattr(o, "__name__", str(o))
                       for o in options)
    raise ConfigError(source, f"{name} must be {want}, not {value!r}")
