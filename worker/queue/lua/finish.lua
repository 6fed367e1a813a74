-- KEYS: job. ARGV: P, id, token, now, expires_at, record_ttl_s, status, code, message, max_attempts,
-- retry ('1' or '0'), idle_ms. A retried job goes back to 'queued' and stays pending, made idle.
local key, id = KEYS[1], ARGV[2]
if not holds(key, ARGV[3]) then return 0 end
local attempts = tonumber(redis.call('HGET', key, 'attempts'))
if ARGV[11] == '1' and attempts < tonumber(ARGV[10]) then
  transition(key, id, 'queued')
  redis.call('HSET', key, 'error_message', ARGV[9], 'progress_step', 0)
  redis.call('HDEL', key, 'lease_token')
  local s = redis.call('HMGET', key, 'stream', 'entry_id', 'worker_id')
  redis.call('XCLAIM', s[1], 'workers', s[3], 0, s[2], 'IDLE', ARGV[12], 'JUSTID')
  return 1
end
finish(key, id, ARGV[7], ARGV[4], ARGV[5], ARGV[6], ARGV[8], ARGV[9])
return 1
