"""The Gymnasium environments and their observation encoding."""
