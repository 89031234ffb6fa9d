"""Corpora: synthetic speech with phoneme timings, sentences, phoneme→viseme table, augmentation.

espeak-ng (``tts.py``) is the optional extra ``tts``; the other modules need only numpy/scipy.
"""
