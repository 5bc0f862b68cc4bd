"""Single realizations: the GP drawn on a grid over the band where the
surface can be (circulant embedding), and the surface mesh of a draw."""
