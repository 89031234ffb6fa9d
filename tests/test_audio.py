"""Audio in: formats, rates, channels, bad files."""

from __future__ import annotations

import subprocess

import numpy as np
import pytest
import soundfile as sf

from stylespeaker.common.errors import InputError
from stylespeaker.reconstruction.audio import load_audio
from stylespeaker.reconstruction.video import ffmpeg_exe


def tone(sr: int, seconds: float = 0.5, freq: float = 440.0) -> np.ndarray:
    t = np.arange(int(sr * seconds)) / sr
    return (0.5 * np.sin(2 * np.pi * freq * t)).astype(np.float32)


@pytest.mark.parametrize("suffix,sr", [(".wav", 16000), (".wav", 44100), (".flac", 48000),
                                       (".ogg", 22050)])
def test_sndfile_formats_any_rate(tmp_path, suffix, sr):
    p = tmp_path / f"a{suffix}"
    sf.write(p, tone(sr), sr)
    a = load_audio(p)
    assert a.sample_rate == 16000 and a.samples.dtype == np.float32
    assert a.duration == pytest.approx(0.5, abs=0.01)
    assert a.source_rate == sr
    spec = np.abs(np.fft.rfft(a.samples))
    assert abs(np.argmax(spec) * 16000 / len(a.samples) - 440) < 5  # pitch survives resampling


def test_stereo_is_mixed_to_mono(tmp_path):
    p = tmp_path / "st.wav"
    left = tone(16000)
    sf.write(p, np.stack([left, 0.5 * left], 1), 16000)
    a = load_audio(p)
    assert a.source_channels == 2 and a.samples.ndim == 1
    assert np.allclose(a.samples, 0.75 * left, atol=1e-4)


@pytest.mark.parametrize("suffix,codec", [(".mp3", "libmp3lame"), (".m4a", "aac")])
def test_compressed_formats_via_ffmpeg(tmp_path, suffix, codec):
    wav = tmp_path / "src.wav"
    sf.write(wav, tone(44100, 1.0), 44100)
    out = tmp_path / f"a{suffix}"
    subprocess.run([ffmpeg_exe(), "-v", "error", "-y", "-i", str(wav), "-c:a", codec,
                    "-ac", "2", str(out)], check=True)
    a = load_audio(out)
    assert a.sample_rate == 16000
    assert a.duration == pytest.approx(1.0, abs=0.06)
    assert 0.2 < float(np.abs(a.samples).max()) < 0.8


def test_silence_is_kept(tmp_path):
    p = tmp_path / "silent.wav"
    sf.write(p, np.zeros(8000, np.float32), 16000)
    a = load_audio(p)
    assert a.duration == pytest.approx(0.5) and a.rms_db() == float("-inf")


def test_real_speech(real_dir):
    a = load_audio(real_dir / "speech" / "sense_and_sensibility_01_austen_64kb-0870.wav")
    assert a.duration > 2 and a.rms_db() > -40


@pytest.mark.parametrize("content,problem", [(b"", "empty file"),
                                             (b"hello, not audio" * 10, "not a readable")])
def test_bad_files(tmp_path, content, problem):
    p = tmp_path / "bad.wav"
    p.write_bytes(content)
    with pytest.raises(InputError, match=problem) as e:
        load_audio(p)
    assert str(e.value).startswith(str(p))


def test_missing_and_folder(tmp_path):
    with pytest.raises(InputError, match="file not found"):
        load_audio(tmp_path / "nope.wav")
    with pytest.raises(InputError, match="folder"):
        load_audio(tmp_path)


def test_text_file_named_mp3(tmp_path):
    p = tmp_path / "x.mp3"
    p.write_text("definitely not an mp3 " * 20)
    with pytest.raises(InputError):
        load_audio(p)
