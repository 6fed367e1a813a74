-- KEYS: job, webhooks. ARGV: id, status ('delivered', 'pending' to retry, 'failed'), retry_at, error.
-- Counts the attempt; a retry stays in webhooks, due at retry_at.
local id = ARGV[1]
if redis.call('HGET', KEYS[1], 'webhook_status') ~= 'pending' then
  redis.call('ZREM', KEYS[2], id)
  return 0
end
redis.call('HINCRBY', KEYS[1], 'webhook_attempts', 1)
redis.call('HSET', KEYS[1], 'webhook_status', ARGV[2])
if ARGV[4] ~= '' then redis.call('HSET', KEYS[1], 'webhook_error', ARGV[4])
else redis.call('HDEL', KEYS[1], 'webhook_error') end
if ARGV[2] == 'pending' then redis.call('ZADD', KEYS[2], ARGV[3], id)
else redis.call('ZREM', KEYS[2], id) end
return 1
