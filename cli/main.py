"""Entry point placeholder, replaced below."""
def main() -> None:  # pragma: no cover
    print("stylespeaker")
