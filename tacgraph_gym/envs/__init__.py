"""The Gymnasium environments, their observation encoding, and the episode steps they share."""
