"""MuJoCo simulated arm and scenes. The core modules import neither torch nor rclpy;
`sim_bridge.node` is the thin rclpy wrapper."""
