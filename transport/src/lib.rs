//! Wire types, codec, topics and pub/sub backends (issue "Agents as processes").
