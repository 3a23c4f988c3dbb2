"""How z is driven: the side-of-focus tracker, the focus-peak fit, eq. 28's drive, the
tilted-target hand-over and the focus wobble, each a small object the loop composes."""
