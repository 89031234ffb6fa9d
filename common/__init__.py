"""The bottom layer: what every layer of the toolkit shares (errors, file I/O, device,
validation, progress, media suffixes). It imports no other stylespeaker package.

- :mod:`.errors`: :class:`~.errors.InputError`, the one-line ``error: <path>: <problem>``.
- :mod:`.fileio`: atomic outputs (``check_output``, ``atomic_path``, ``atomic_dir``) and JSON.
- :mod:`.device`: :func:`~.device.resolve_device` (``auto`` | ``cpu`` | ``cuda[:N]``).
- :mod:`.validate`: frame rate, α and window checks shared by the API and the CLI.
- :mod:`.progress`: the :data:`~.progress.Progress` callback type.
- :mod:`.media`: the file suffixes read as video, audio and mesh sequences.
"""
