"""Physical parts of the stage: amplifier, charge circuit, mechanics, sensing."""
