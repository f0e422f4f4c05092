"""The seed spiking BEV LiDAR detector, its data pipeline, losses, training and evaluation."""
