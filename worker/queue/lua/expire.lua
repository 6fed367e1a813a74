-- ARGV: P, now. Succeeded jobs past expires_at become 'expired' (their video key has timed out).
local ids = redis.call('ZRANGEBYSCORE', P .. 'expiring', '-inf', ARGV[2])
for _, id in ipairs(ids) do
  local key = P .. 'job:' .. id
  if redis.call('HGET', key, 'status') == 'succeeded' then redis.call('HSET', key, 'status', 'expired') end
  redis.call('DEL', P .. 'video:' .. id)
  redis.call('ZREM', P .. 'expiring', id)
end
return #ids
