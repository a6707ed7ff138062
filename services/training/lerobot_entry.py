"""`python -m services.training.lerobot_entry ARGS`: lerobot-train with exact step numbers in
its log lines (lerobot prints `step:2K`; the run's metrics need every step, so its number
formatter is replaced before the trainer starts). Everything else is lerobot's own `main()`."""

from __future__ import annotations


def main() -> None:
    import lerobot.utils.logging_utils as logging_utils
    from lerobot.scripts.lerobot_train import main as lerobot_main

    logging_utils.format_big_number = lambda num, precision=0: str(num)
    lerobot_main()


if __name__ == "__main__":
    main()
