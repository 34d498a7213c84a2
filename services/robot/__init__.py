"""Robot service: followers, base, lidar and cameras behind one backend seam."""
