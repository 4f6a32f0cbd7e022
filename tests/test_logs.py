"""anchorvla_jax.logs: what reaches the console and what only the log file."""

import logging

from anchorvla_jax.logs import quiet_library_logs


def test_console_keeps_the_projects_messages_and_real_warnings(tmp_path, capsys):
    root = logging.getLogger()
    saved = (list(root.handlers), root.level)
    try:
        path = quiet_library_logs(tmp_path / "run.log")
        logging.getLogger("anchorvla_jax.training.run").info("the project's own message")
        logging.getLogger("jax._src.xla_bridge").info("library info line")
        logging.getLogger("absl").warning("Metadata file does not exist: /run/checkpoints/6/state/_CHECKPOINT_METADATA")
        logging.getLogger("orbax").warning("a library warning that matters")
        for handler in root.handlers:
            handler.flush()
        console = capsys.readouterr().err
        assert "the project's own message" in console and "a library warning that matters" in console
        assert "library info line" not in console and "Metadata file does not exist" not in console
        log = path.read_text()
        assert all(text in log for text in ("library info line", "Metadata file does not exist", "project's own"))
    finally:
        for handler in list(root.handlers):
            root.removeHandler(handler)
        for handler in saved[0]:
            root.addHandler(handler)
        root.setLevel(saved[1])
