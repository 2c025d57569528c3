"""ptp's wire contract: messages (proto.messages), arrays (proto.arrays), topics and keys."""
