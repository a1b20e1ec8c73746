"""What lets a person see the arm: the live Foxglove view, the Foxglove layout, a video."""
