-- KEYS: webhooks. ARGV: now, hold_until, limit. The due deliveries (score <= now), each made due again
-- only at hold_until, so another dispatcher does not send it meanwhile. Returns their job ids.
local ids = redis.call('ZRANGEBYSCORE', KEYS[1], '-inf', ARGV[1], 'LIMIT', 0, ARGV[3])
for _, id in ipairs(ids) do redis.call('ZADD', KEYS[1], ARGV[2], id) end
return ids
