"""
The twin: ``Twin`` (dynamics + stress + fatigue + resonance), the one object node and replay drive.

Also the window table, stamped input buffers and resampling, the compiled kernels' cache and the
rating report. No ROS, rerun or mcap imports.
"""
